"""The run report: every clip's audit, the privacy scan, and the overall decision."""

from __future__ import annotations

from anonymizer.audit.records import ClipAudit, PrivacyAudit, RunReport


def build_run_report(config, clips: list[ClipAudit], failed_inputs: int, privacy: PrivacyAudit) -> RunReport:
    """A run passes when it audited at least one clip, every clip passed, the privacy scan found
    nothing and no input failed."""
    return RunReport(
        pipeline=config.name,
        clips=clips,
        failed_inputs=failed_inputs,
        privacy=privacy,
        passed=bool(clips) and privacy.passed and all(c.passed for c in clips) and failed_inputs == 0,
    )

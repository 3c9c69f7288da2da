"""Subject roles: roster and override files, matching, proposals, and what may be released."""

from __future__ import annotations

import tomllib

import pytest

from anonymizer.core.errors import InputError
from anonymizer.core.records import Role, RoleBasis
from anonymizer.track.config import RolesConfig
from anonymizer.track.roles import (
    TrackEvidence,
    assign_roles,
    load_clip_overrides,
    load_overrides,
    load_roster,
    override_template,
    releasable,
)

CONFIG = RolesConfig()

ROSTER_CSV = """label,role,age_months,sex,height_cm,consent
C01,child,74,f,117,yes
C02,child,98,m,,no
T01,adult,,f,168,yes
R2,other,,,,no
"""


@pytest.fixture()
def roster(tmp_path):
    path = tmp_path / "roster.csv"
    path.write_text(ROSTER_CSV)
    return load_roster(path)


def _evidence():
    return [
        TrackEvidence(0, "s0", apparent_age_years=5.8, height_m=1.16),
        TrackEvidence(1, "s1", apparent_age_years=9.0, height_m=1.33),
        TrackEvidence(2, "s2", apparent_age_years=34.0, height_m=1.69),
        TrackEvidence(3, "s3"),
    ]


def test_csv_and_toml_rosters_read_the_same(tmp_path, roster):
    toml = tmp_path / "roster.toml"
    toml.write_text(
        '[[subject]]\nlabel = "C01"\nrole = "child"\nage_months = 74\nsex = "f"\nheight_cm = 117\nconsent = true\n'
        '[[subject]]\nlabel = "C02"\nrole = "child"\nage_months = 98\nsex = "m"\nconsent = false\n'
        '[[subject]]\nlabel = "T01"\nrole = "adult"\nsex = "f"\nheight_cm = 168\nconsent = true\n'
        '[[subject]]\nlabel = "R2"\nrole = "other"\nconsent = false\n'
    )
    assert load_roster(toml) == roster
    assert roster.get("C01").age_years == pytest.approx(74 / 12) and roster.get("C02").consent is False


def test_bad_rosters_report_every_problem(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("label,role,age_months,consent\nC01,kid,-3,maybe\nC01,child,12,yes\n")
    with pytest.raises(InputError) as info:
        load_roster(bad)
    message = str(info.value)
    assert str(bad) in message and "row 2 role" in message and "row 2 age_months" in message
    assert "row 2 consent" in message and "'C01' appears more than once" in message
    unknown = tmp_path / "unknown.csv"
    unknown.write_text("label,role,name\nC01,child,Alice\n")
    with pytest.raises(InputError, match="unknown: name"):
        load_roster(unknown)
    with pytest.raises(InputError, match=r"\.csv or \.toml"):
        load_roster(tmp_path / "roster.xlsx")


def test_without_roster_roles_are_proposed_and_unconfirmed():
    decisions = assign_roles(_evidence(), CONFIG)
    roles = [d.role for d in decisions]
    assert [r.role for r in roles] == [Role.CHILD, Role.CHILD, Role.ADULT, Role.UNASSIGNED]
    assert [r.basis for r in roles] == [RoleBasis.PROPOSED] * 3 + [RoleBasis.NONE]
    assert not any(r.confirmed or r.consented for r in roles)
    assert not any(releasable(r) for r in roles)
    tall = assign_roles([TrackEvidence(0, "s", height_m=1.75)], CONFIG)[0].role
    assert tall.role == Role.ADULT and tall.apparent_age_years is None


def test_roster_matches_by_age_and_height_but_never_confirms_a_child(roster):
    decisions = {d.role.track_id: d for d in assign_roles(_evidence(), CONFIG, roster)}
    assert decisions[0].label == "C01" and decisions[0].role.basis == RoleBasis.ROSTER
    assert decisions[0].role.role == Role.CHILD and not decisions[0].role.confirmed and not releasable(decisions[0].role)
    assert decisions[1].label == "C02" and not decisions[1].role.consented
    # An adult matched by the roster is confirmed: leaving someone out is safe.
    assert decisions[2].label == "T01" and decisions[2].role.role == Role.ADULT and decisions[2].role.confirmed
    assert decisions[3].label is None and decisions[3].role.role == Role.UNASSIGNED


def test_ambiguous_roster_matches_stay_proposals(roster):
    twins = [TrackEvidence(0, "a", apparent_age_years=6.2), TrackEvidence(1, "b", apparent_age_years=6.4)]
    decisions = assign_roles(twins, CONFIG, roster)
    assert all(d.label is None and d.role.basis == RoleBasis.PROPOSED for d in decisions)


def test_override_confirms_and_consent_comes_from_the_roster(tmp_path, roster):
    path = tmp_path / "clipA.toml"
    path.write_text('clip = "clipA"\n[[track]]\nid = 0\nsubject = "C01"\n[[track]]\nid = 1\nsubject = "C02"\n[[track]]\nid = 3\nrole = "other"\n')
    overrides = load_overrides(path, "clipA")
    decisions = {d.role.track_id: d for d in assign_roles(_evidence(), CONFIG, roster, overrides)}
    assert decisions[0].role.basis == RoleBasis.OVERRIDE and releasable(decisions[0].role)
    assert decisions[1].role.confirmed and not releasable(decisions[1].role)  # C02 has no consent
    assert decisions[3].role.role == Role.OTHER and decisions[3].role.confirmed and decisions[3].label is None
    child_without_roster = tmp_path / "clipB.toml"
    child_without_roster.write_text('[[track]]\nid = 0\nrole = "child"\n')
    (decision, *_) = assign_roles(_evidence(), CONFIG, None, load_overrides(child_without_roster))
    assert decision.role.confirmed and not decision.role.consented and not releasable(decision.role)


def test_bad_overrides_are_refused(tmp_path, roster):
    path = tmp_path / "clipA.toml"
    path.write_text('clip = "other"\n[[track]]\nid = 0\nsubject = "C01"\nrole = "child"\n[[track]]\nid = 0\nrole = "adult"\n')
    with pytest.raises(InputError) as info:
        load_overrides(path, "clipA")
    message = str(info.value)
    assert "names 'other'" in message and "track 0 is named more than once" in message and "exactly one of subject and role" in message
    path.write_text('[[track]]\nid = 9\nrole = "adult"\n[[track]]\nid = 0\nsubject = "Z99"\n')
    with pytest.raises(InputError) as info:
        assign_roles(_evidence(), CONFIG, roster, load_overrides(path), overrides_file=path)
    assert "track 9 is not a track" in str(info.value) and "'Z99' is not in the roster" in str(info.value)


def test_each_clip_reads_its_own_override_file(tmp_path):
    (tmp_path / "roster.csv").write_text(ROSTER_CSV)
    roster = load_roster(tmp_path / "roster.csv")
    overrides = tmp_path / "overrides"
    overrides.mkdir()
    (overrides / "clipA.toml").write_text('[[track]]\nid = 0\nsubject = "C01"\n')
    decisions = assign_roles(_evidence(), CONFIG, roster, load_clip_overrides(overrides, "clipA"))
    assert releasable(decisions[0].role)
    assert load_clip_overrides(overrides, "clipB") is None
    other_clip = assign_roles(_evidence(), CONFIG, roster, load_clip_overrides(overrides, "clipB"))
    assert not any(releasable(d.role) for d in other_clip)


def test_override_template_confirms_nothing_by_itself():
    roles = [d.role for d in assign_roles(_evidence(), CONFIG)]
    text = override_template("clipA", roles)
    assert tomllib.loads(text) == {"clip": "clipA"}
    assert text.count("# [[track]]") == 4 and "apparent age 5.8 y" in text

"""Audit: kinematic fidelity and privacy checks, and the report."""

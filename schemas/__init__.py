"""Versioned schema files of the unified human motion data framework (data only)."""

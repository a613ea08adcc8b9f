"""The lab: studies as plans, notes and pages beside the package (studies/README.md)."""

"""Exports of a table to renderers and interchange formats (issue 14)."""

"""Take a table to the renderer: writers of measured and analytic formats (issue 14)."""

"""poscon: placeholder while the API is written."""

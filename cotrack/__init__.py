"""cotrack."""

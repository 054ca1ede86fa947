"""hgplvm."""

"""msgs."""

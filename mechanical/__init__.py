"""mechanical package."""

"""ocusim package."""

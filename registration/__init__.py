"""Registration: aligning the range maps of several views and merging them (not built yet)."""

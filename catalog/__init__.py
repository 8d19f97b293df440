"""The versioned catalog of relightable assets (SQLite + immutable zarr versions)."""

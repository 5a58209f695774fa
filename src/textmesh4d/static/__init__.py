"""textmesh4d.static."""

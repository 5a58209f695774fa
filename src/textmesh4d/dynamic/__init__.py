"""textmesh4d.dynamic."""

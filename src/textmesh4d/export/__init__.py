"""textmesh4d.export."""

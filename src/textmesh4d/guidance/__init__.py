"""textmesh4d.guidance."""

"""One router per resource: health, scenes, missions, tiles, jobs, the map viewer."""

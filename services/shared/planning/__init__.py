"""Planning geometry the planner and the ground station both need: search areas, the camera
footprint, search paths and the coverage patterns, routing around no-fly zones, the plan (legs,
energy, trajectory) and the planner's config."""

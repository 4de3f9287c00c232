"""Planning geometry the planner and the ground station both need: search areas, the camera
footprint, the coverage patterns, the plan (legs, energy, trajectory) and the planner's config."""

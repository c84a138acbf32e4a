"""The embedded synthetic navigation world (docs/world.md).

- `render.Renderer`: numpy column raycaster, egocentric RGB from an exact pose;
- `layout.generate_layout`, `texture_sets.build_texture_set`: seeded maps and looks;
- `presets.ENVIRONMENTS` / `PRESETS`: the world_* environments and generation sizes;
- `drive.Driver`: robot-like 4 fps trajectories;
- `generate.generate(GenerateConfig(...))`: datasets in the GNM/NWM format (`arforcing world generate`);
- `sim.World`: the closed-loop simulator (reset / render / step / goal_reached);
- `miniworld_backend.MiniWorldSim`: the optional MiniWorld backend (extra `arforcing[miniworld]`).

Submodules are imported explicitly; importing this package loads nothing heavy.
"""

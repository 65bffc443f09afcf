"""The embedded simulator: a vectorised world on a LaneGraph (`vlmrl.sim.world.SimWorld`).

dynamics: the ego's kinematic bicycle; lanes: per-map arrays (resampled lanes, conflicts, drivable
raster); idm: car following; traffic: background vehicles; collisions: oriented-box overlap.
"""

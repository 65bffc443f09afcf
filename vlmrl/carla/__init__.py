"""The CARLA server backend: `CarlaWorld` implements the World protocol over the `carla` client.

`vlmrl.carla.client` is the one module that imports `carla`; `server` starts and stops servers vlmrl owns;
`maps` compiles the server's map into our LaneGraph; `frames` converts poses; `sensors` and `actors` keep
what sensors report and what we spawned. See docs/carla.md.
"""

from vlmrl.carla.world import CarlaWorld

__all__ = ["CarlaWorld"]

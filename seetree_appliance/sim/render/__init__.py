"""RGB-D renderer of the simulated orchard: what a sideways D435 sees, with per-instance truth.

    scene = Scene.from_world(world, rng)
    renderer = Renderer(scene, RenderConfig.from_presets("848x480", "sun"))
    frame = renderer.render(CameraPose(x_m, y_m, yaw_rad), frame_seed=0)
    frame.bgr, frame.depth_mm, frame.instance_id, frame.instances

See docs/renderer.md for what is drawn, the depth-noise model and the dataset layout.
"""

from seetree_appliance.sim.render.config import (
                                                 INTRINSICS_PRESETS,
                                                 LIGHTING_PRESETS,
                                                 Lighting,
                                                 RenderConfig,
                                                 intrinsics_preset,
                                                 lighting_preset,
)
from seetree_appliance.sim.render.renderer import (
                                                 CameraPose,
                                                 InstanceTruth,
                                                 RenderedFrame,
                                                 Renderer,
)
from seetree_appliance.sim.render.scene import Scene

__all__ = [
                                                 "INTRINSICS_PRESETS",
                                                 "LIGHTING_PRESETS",
                                                 "CameraPose",
                                                 "InstanceTruth",
                                                 "Lighting",
                                                 "RenderConfig",
                                                 "RenderedFrame",
                                                 "Renderer",
                                                 "Scene",
                                                 "intrinsics_preset",
                                                 "lighting_preset",
]

"""The settings the panel shows and the operators read (one PropertyGroup on the Scene).

Data form: Blender properties; :func:`params` turns them into the plain dict of
:func:`triflow.tasks.run_task`.
"""

from __future__ import annotations

import math

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

_DEVICES = None


def device_items(self, context):
    """``auto`` plus what torch reports (imported on first use, never at register)."""
    global _DEVICES
    if _DEVICES is None:
        items = [("AUTO", "Auto", "CUDA, then MPS, then CPU"), ("CPU", "CPU", "The processor")]
        try:
            import torch
            if torch.cuda.is_available():
                items.append(("CUDA", f"CUDA ({torch.cuda.get_device_name(0)})", "NVIDIA GPU"))
            if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
                items.append(("MPS", "MPS (Apple GPU)", "Metal"))
        except ImportError:
            pass
        _DEVICES = items
    return _DEVICES


class TriflowSettings(bpy.types.PropertyGroup):
    faces: IntProperty(name="Target Faces", default=2000, min=4, soft_max=50000,
                       description="Triangle count the model is asked for")
    quad_ratio: FloatProperty(name="Quad Ratio", default=0.95, min=0.0, max=1.0)
    resolution: IntProperty(name="Resolution", default=256, min=64, max=512,
                            description="Extraction grid (voxels per side)")
    device: EnumProperty(name="Device", items=device_items)
    seed: IntProperty(name="Seed", default=0, min=0)
    tau: FloatProperty(name="τ (root threshold)", default=0.5, min=0.05, max=4.0,
                       description="Root threshold in voxels")
    lambda_t: FloatProperty(name="λt (topology weight)", default=0.0, min=0.0, max=10.0,
                             description="Pull of the vertices towards the predicted ones (0: the surface fit places them)")
    tolerance: FloatProperty(name="Geometry Tolerance", default=0.5, min=0.0, max=8.0,
                             description="Under a face budget, how far (RMS, in voxels of the model's "
                                         "grid) a region's one vertex may stand from its surface before "
                                         "the region keeps more vertices (0: one vertex a region)")
    steps: IntProperty(name="Sampling Steps", default=0, min=0, max=200,
                       description="Euler steps of the flow (0: the weights' own)")
    views: IntProperty(name="Mirrored Views", default=0, min=0, max=4,
                       description="Copies of the input mirrored in x, y and both whose fields are "
                                   "mirrored back and averaged (0: the weights' own)")
    join_quads: BoolProperty(name="Join Triangles into Quads", default=True)
    mark_sharp: BoolProperty(name="Smooth by Angle", default=True,
                             description="Smooth shading with sharp edges above the angle")
    sharp_angle: FloatProperty(name="Angle", default=math.radians(30.0), min=0.0, max=math.pi,
                               subtype="ANGLE")
    transfer_data: BoolProperty(name="Transfer UVs, Materials, Normals", default=True)
    hide_original: BoolProperty(name="Hide Original", default=False)
    lod_budgets: StringProperty(name="LOD Budgets", default="6000,3000,1000",
                                description="Comma-separated triangle caps, LOD0 first")
    show_advanced: BoolProperty(name="Advanced", default=False)


def params(s: TriflowSettings) -> dict:
    return {"faces": int(s.faces), "quad_ratio": float(s.quad_ratio), "resolution": int(s.resolution),
            "device": s.device.lower(), "seed": int(s.seed), "tau": float(s.tau),
            "lambda_t": float(s.lambda_t), "steps": int(s.steps) or None,
            "views": int(s.views) or None,
            "up": "z",                                  # Blender's world is z-up
            "tolerance": float(s.tolerance) or None}


def budgets(text: str) -> list[int]:
    from ..errors import TriflowError
    try:
        out = [int(x) for x in text.replace(";", ",").split(",") if x.strip()]
    except ValueError:
        raise TriflowError(f"LOD budgets must be comma-separated integers, got {text!r}") from None
    if not out or min(out) < 4:
        raise TriflowError(f"LOD budgets must be integers >= 4, got {text!r}")
    return out

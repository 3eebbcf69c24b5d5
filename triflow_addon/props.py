"""The settings the panel shows and the operators read (one PropertyGroup on the Scene).

Data form: Blender properties; :func:`params` turns them into the plain dict of
:func:`triflow.tasks.run_task`.
"""

from __future__ import annotations

import math

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..options import DEFAULTS, PANEL_FACES

#: Devices the panel offers; none of them imports anything to be listed (the UI thread
#: never loads torch). CPU is the bundled numpy runtime; a GPU needs a torch built with
#: it, in Blender's Python or in the External Python of the preferences; a job asked for
#: a GPU that is not there fails with a message that says so.
#: Each item's number is fixed (the preferences store it): a new device goes at a new
#: number, so saved preferences never come back as another device.
DEVICE_ITEMS = [
    ("AUTO", "Auto", "A GPU where a torch with CUDA or MPS is installed, else the CPU", 0),
    ("CPU", "CPU", "The processor (the bundled runtime, no torch needed)", 1),
    ("CUDA", "CUDA", "NVIDIA GPU (needs a CUDA torch: see External Python in the preferences)", 2),
    ("MPS", "MPS", "Apple GPU (needs torch in Blender's Python or the External Python)", 3),
]


class TriflowSession(bpy.types.PropertyGroup):
    """What belongs to this artist's session, not to the scene (on the window manager, which
    is not saved into .blend files): the device of this machine."""

    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="AUTO",
                         description="Where the networks run on this machine (Auto: the preferences' "
                                     "Default Device); not saved in the .blend")


class TriflowSettings(bpy.types.PropertyGroup):
    faces: IntProperty(name="Target Faces", default=PANEL_FACES, min=4, soft_max=50000,
                       description="Faces of the result as Blender's statistics show them (quads and "
                                   "triangles with Join Triangles into Quads on, else triangles), "
                                   "matched to 95–100 % and capped at it")
    quad_ratio: FloatProperty(name="Quad Ratio", default=DEFAULTS["quad_ratio"], min=0.0, max=1.0,
                              description="How much of the result the model lays out as quads "
                                          "(triangle pairs), from 0 (triangles) to 1")
    resolution: IntProperty(name="Resolution", default=DEFAULTS["resolution"], min=64, max=512,
                            description="Extraction grid (voxels per side)")
    weights: EnumProperty(name="Model", default="FINE",
                          items=[("FINE", "Fine", "The networks that predict the field on the extraction's "
                                                  "256³ grid: the surface closest to the input", 0),
                                 ("DRAFT", "Draft", "The networks at 64³: several times faster, the surface "
                                                    "coarser (for trying settings)", 1)],
                          description="Which bundled networks predict the field (a Weights Folder in the "
                                      "preferences replaces both)")
    seed: IntProperty(name="Seed", default=DEFAULTS["seed"], min=0,
                      description="The sampled field's random seed: the same seed gives the same mesh")
    tau: FloatProperty(name="τ (root threshold)", default=DEFAULTS["tau"], min=0.05, max=4.0,
                       description="Root threshold in voxels")
    lambda_t: FloatProperty(name="λt (topology weight)", default=DEFAULTS["lambda_t"], min=0.0, max=10.0,
                             description="Pull of the vertices towards the predicted ones (0: the surface fit places them)")
    tolerance: FloatProperty(name="Geometry Tolerance", default=DEFAULTS["tolerance"], min=0.0, max=8.0,
                             description="Under a face budget, how far (RMS, in voxels of the model's "
                                         "grid) a region's one vertex may stand from its surface before "
                                         "the region keeps more vertices (0: one vertex a region)")
    steps: IntProperty(name="Sampling Steps", default=0, min=0, max=200,
                       description="Euler steps of the flow (0: the weights' own)")
    views: IntProperty(name="Mirrored Views", default=0, min=0, max=4,
                       description="Copies of the input mirrored in x, y and both whose fields are "
                                   "mirrored back and averaged (0: the weights' own)")
    symmetry: EnumProperty(name="Symmetry", default="NONE",
                           items=[("NONE", "None", "No symmetry", 0),
                                  ("X", "X", "Mirror-symmetric across the object's local YZ plane", 1),
                                  ("Y", "Y", "Mirror-symmetric across the object's local XZ plane", 2),
                                  ("Z", "Z", "Mirror-symmetric across the object's local XY plane", 3)],
                           description="Make the result mirror-symmetric in the object's local space "
                                       "(the side of the axis above its origin is kept and mirrored)")
    hard_edges: BoolProperty(name="Follow Hard Edges", default=False,
                             description="Lay the result's edges along the source's creases sharper than "
                                         "the angle (where the source is flat on both sides: a voxel "
                                         "remesh's steps are no creases)")
    hard_angle: FloatProperty(name="Angle", default=math.radians(30.0), min=math.radians(1.0),
                              max=math.radians(179.0), subtype="ANGLE",
                              description="Creases whose faces meet above this angle are followed")
    one_sheet: BoolProperty(name="Open Parts as One Sheet", default=DEFAULTS["one_sheet"],
                            description="Open parts with no inside (leaves, cloth, cards) come back as "
                                        "one sheet with a boundary, facing as the input; off: as the "
                                        "closed shell the voxel band thickens them into")
    join_quads: BoolProperty(name="Join Triangles into Quads", default=True,
                             description="Join the result's triangle pairs into quads (normals within 40°, "
                                         "corners within 90° ± 40°)")
    mark_sharp: BoolProperty(name="Smooth by Angle", default=True,
                             description="Smooth shading with sharp edges above the angle")
    sharp_angle: FloatProperty(name="Angle", default=math.radians(30.0), min=0.0, max=math.pi,
                               subtype="ANGLE", description="Edges whose faces meet above this angle are sharp")
    transfer_data: BoolProperty(name="Transfer UVs, Materials, Normals", default=True,
                                description="Carry the original's UVs, materials and custom normals over "
                                            "to the result (nearest face)")
    hide_original: BoolProperty(name="Hide Original", default=False,
                                description="Hide the original object once its result is made")
    lod_budgets: StringProperty(name="LOD Budgets", default="6000,3000,1000",
                                description="Comma-separated face caps, LOD0 first, counted as Target "
                                            "Faces counts them")


def options(s: TriflowSettings, session: TriflowSession | None = None):
    """The panel's :class:`~triflow.options.RetopoOptions` (0 in a field: the default), on
    ``session``'s device (none: Auto)."""
    from ..options import RetopoOptions
    return RetopoOptions(faces=int(s.faces), quad_ratio=float(s.quad_ratio), resolution=int(s.resolution),
                         device=session.device.lower() if session is not None else "auto", seed=int(s.seed),
                         weights=s.weights.lower(),
                         tau=float(s.tau),
                         lambda_t=float(s.lambda_t), steps=int(s.steps) or None, views=int(s.views) or None,
                         up="z",                                  # Blender's world is z-up
                         tolerance=float(s.tolerance) or None, one_sheet=bool(s.one_sheet),
                         symmetry=None if s.symmetry == "NONE" else s.symmetry.lower(),
                         hard_edges=math.degrees(s.hard_angle) if s.hard_edges else 0.0)


def budgets(text: str) -> list[int]:
    from ..errors import TriflowError
    try:
        out = [int(x) for x in text.replace(";", ",").split(",") if x.strip()]
    except ValueError:
        raise TriflowError(f"LOD budgets must be comma-separated integers, got {text!r}") from None
    if not out or min(out) < 4:
        raise TriflowError(f"LOD budgets must be integers >= 4, got {text!r}")
    return out

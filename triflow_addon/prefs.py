"""Add-on preferences: default device, threads, an external Python, other weights.

Data form: Blender properties on the add-on's ``AddonPreferences`` (``bl_idname`` is
the add-on's package, whatever name Blender gives it).
"""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from . import props

ADDON = __package__.rpartition(".")[0]


class TriflowPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON

    device: EnumProperty(name="Default Device", default="AUTO", items=props.DEVICE_ITEMS,
                         description="Used when the panel's device is Auto")
    threads: IntProperty(name="Threads", default=0, min=0, max=256,
                         description="CPU threads for the model and the extraction (0 = all)")
    external_python: StringProperty(
        name="External Python", subtype="FILE_PATH",
        description="A Python with a CUDA torch and this package installed; jobs then run there")
    weights: StringProperty(name="Weights Folder", subtype="DIR_PATH",
                            description="Other weights (checked like the bundled ones); empty = bundled")

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "device")
        col.prop(self, "threads")
        col.prop(self, "external_python")
        col.prop(self, "weights")


def get(context):
    addon = context.preferences.addons.get(ADDON)
    return addon.preferences if addon else None

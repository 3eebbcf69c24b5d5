"""The sidebar panel (3D view → N → TriFlow).

Data form: draws :class:`.props.TriflowSettings` and the three operators.
"""

from __future__ import annotations

import bpy


def object_menu(self, context):
    """The operators in 3D view → Object (so that F3 search finds them)."""
    layout = self.layout
    layout.separator()
    layout.operator("triflow.retopologize", icon="MOD_REMESH")
    layout.operator("triflow.generate_lods", icon="MOD_DECIM")
    layout.operator("triflow.transfer_topology", icon="MOD_DATA_TRANSFER")


class TRIFLOW_PT_main(bpy.types.Panel):
    bl_label = "TriFlow"
    bl_idname = "TRIFLOW_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "TriFlow"

    def draw(self, context):
        s = context.scene.triflow
        col = self.layout.column()
        col.prop(s, "faces")
        col.prop(s, "quad_ratio", slider=True)
        col.prop(s, "resolution")
        col.prop(s, "weights")
        col.prop(context.window_manager.triflow, "device")
        col.prop(s, "seed")
        col.prop(s, "symmetry", expand=True)
        row = col.row()
        row.prop(s, "hard_edges")
        sub = row.row()
        sub.active = s.hard_edges
        sub.prop(s, "hard_angle", text="")
        # open or closed per region and window, not saved in the user's .blend
        header, body = col.panel("TRIFLOW_PT_advanced", default_closed=True)
        header.label(text="Advanced")
        if body is not None:
            for name in ("tau", "lambda_t", "tolerance", "steps", "views"):
                body.prop(s, name)
        out = col.box()
        out.label(text="Output")
        out.prop(s, "one_sheet")
        out.prop(s, "join_quads")
        row = out.row()
        row.prop(s, "mark_sharp")
        sub = row.row()
        sub.active = s.mark_sharp
        sub.prop(s, "sharp_angle", text="")
        out.prop(s, "transfer_data")
        out.prop(s, "hide_original")
        col.operator("triflow.retopologize", icon="MOD_REMESH")
        col.separator()
        col.prop(s, "lod_budgets")
        col.operator("triflow.generate_lods", icon="MOD_DECIM")
        col.separator()
        col.operator("triflow.transfer_topology", icon="MOD_DATA_TRANSFER")

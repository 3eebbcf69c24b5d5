"""The sidebar panel (3D view → N → TriFlow).

Data form: draws :class:`.props.TriflowSettings` and the three operators.
"""

from __future__ import annotations

import bpy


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
        col.prop(s, "device")
        col.prop(s, "seed")
        box = col.box()
        box.prop(s, "show_advanced", icon="TRIA_DOWN" if s.show_advanced else "TRIA_RIGHT", emboss=False)
        if s.show_advanced:
            box.prop(s, "tau")
            box.prop(s, "lambda_t")
            box.prop(s, "tolerance")
            box.prop(s, "steps")
            box.prop(s, "views")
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

"""The Blender side of the evaluation (bpy): Blender's own peers (Decimate, QuadriFlow) and
the click-to-object benchmark. Left out of the extension zip."""

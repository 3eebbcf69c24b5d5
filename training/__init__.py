"""Training the bundled networks, kept apart from inference: the split (``split``,
``split.csv``), the data (``data``), the trainer (``train``), its loss plots (``plot``) and
its configs (``configs/``). The Blender extension leaves this folder out; inference
(``model/generate.py``, ``model/runtime.py``) imports nothing from it."""

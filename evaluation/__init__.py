"""How good TriFlow is, kept apart from the product: the evaluation beside its peers
(``evaluate``, ``peers``), the networks' skill (``quality``), the stage benchmarks
(``bench``) and the headless renderer of its contact sheets (``render``). The Blender
extension leaves this folder out; nothing the extension runs imports it."""

"""The networks of TriFlow: their definitions and trainer-side loading in torch (``sparse``,
``nets``, ``flownet``, ``flow``, ``weights``), the bundled numpy runtime that runs them without
torch (``runtime``) and the sampler of the field (``generate``)."""

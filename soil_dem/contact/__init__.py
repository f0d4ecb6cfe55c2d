"""Contact sub-models, each a small Taichi function with a scalar signature.

``law.contact_law`` composes them (normal elastic + cohesion, damping, tangential, rolling)
in EDEM's definitions; the kernels call it and ``law.break_overlap``.  ``pair_table`` defines
the per-pair parameters they read; ``jkr`` is the JKR law on the host side (no Taichi).
"""

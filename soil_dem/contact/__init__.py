"""Contact sub-models, each a small Taichi function with a scalar signature.

``law.contact_law`` composes them (normal elastic + cohesion, damping, tangential, rolling)
in EDEM's definitions, as written; the kernels evaluate the same law as
``law.contact_law_fast`` (rearranged; tests compare the two) and release contacts with
``law.released``.  ``pair_table`` defines
the per-pair parameters they read; ``jkr`` is the JKR law on the host side (no Taichi).
"""

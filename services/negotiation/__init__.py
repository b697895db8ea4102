"""The game-theoretic second layer (paper Sec. III-B, eqs. 5-9, Algorithm 1).

Modules: ``controllers`` (the sets Pi), ``game`` (rollouts along paths, interaction kernel),
``rewards`` (features, weight cards), ``irl`` (maximum-entropy fit), ``belief`` (quantal response,
eqs. 8-9, Algorithm 1), ``logic`` (the per-pair API and the pipeline stage), ``service`` (the Zenoh
shell), ``cli`` (``nabrt negotiation``). Import what you need from the modules; this package
imports nothing heavy.
"""

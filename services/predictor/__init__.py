"""The learned first layer (paper Sec. III-A): a trajectory predictor and its error margins.

- ``features``: histories (``history_from_states``), causal state estimates, model inputs.
- ``lanes``: map features (candidate lane paths from ``common.maps.LaneMap``).
- ``model``: the multi-modal MLP (torch).
- ``dataset`` / ``train``: windows from the TAF-BW logs, the vehicle crc32 split, seeded training
  (``nabrt predictor train``); the shipped weights are ``weights/model.safetensors`` with the card
  ``weights/model.json`` (data, split, hyper-parameters, metrics, margins).
- ``margins``: D_a and D_omega from validation-error percentiles.
- ``evaluate``: ADE/FDE against constant velocity and CTRV, bound coverage (``nabrt predictor eval``).
- ``logic``: ``Predictor.load`` / ``Predictor.predict`` and the streaming ``PredictionStage``.
- ``service``: ``serve(cfg, worker)`` for ``nabrt serve predictor``.

Torch is imported lazily (model, training, loading, inference): importing ``cli``, ``logic`` or
``features`` does not import it.
"""

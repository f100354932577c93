"""Public, dependency-free utilities every package imports (atomic writers, config loading, checks, safe pickles).

Nothing here imports cv2, torch, pybullet or another module of this project, so any package can use it:

* :mod:`simdata.utils.atomic`: ``atomic_write_bytes`` / ``_text`` / ``_json``, ``atomic_save``
  (any serialiser writing to a file object), ``write_temp`` for multi-file commits;
* :mod:`simdata.utils.checks`: one-line ``ValueError`` checks naming the argument
  (``check_number``, ``check_integer``, ``check_pair``, ``check_choice``, ``check_bool``,
  ``check_shape``, ``check_finite``, ``check_array``);
* :mod:`simdata.utils.config`: config dataclasses with declared field bounds (``bounded``,
  ``check_bounds``) loaded from YAML / JSON dicts with unknown-key errors (``from_dict``);
* :mod:`simdata.utils.pickles`: the restricted pickle loader;
* :mod:`simdata.utils.outputs`: output folders proven writable, filled all at once;
* :mod:`simdata.utils.cli`: the scripts' one-line errors (``OneLineParser``, ``fail``);
* :mod:`simdata.utils.lock`: one writer per output (``exclusive_lock``, an ``fcntl.flock`` held for a run).
"""

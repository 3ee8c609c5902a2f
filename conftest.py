"""Collection settings for the doctests under src/: the Gymnasium environments
(``ballplate.gym``) need gymnasium, an optional dependency (``ballplate[rl]``)."""

import importlib.util

collect_ignore_glob = [] if importlib.util.find_spec("gymnasium") else ["src/ballplate/gym/*"]

"""Test-session settings: an isolated on-disk cache (never the user's ~/.cache)."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("BALLPLATE_CACHE_DIR", tempfile.mkdtemp(prefix="ballplate-test-cache-"))

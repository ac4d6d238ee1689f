"""The browser the browser tests drive (headless Chromium), None where none is installed."""

from __future__ import annotations

import shutil

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)

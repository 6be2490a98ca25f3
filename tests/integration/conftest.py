"""Integration tier: real Zenoh peers on tcp/127.0.0.1, multicast scouting off, free ports.

Shared pieces (sessions, ports, a small teacher model) live in ``mesh_peers.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))  # so test modules can import mesh_peers

"""Perception (DESIGN.md §2.2–§2.4): label maps → scene graphs → GCN → RRF.

Import-light on purpose: sandboxed questioners import :mod:`owdl_mesh.perception.rrf`, so
this package imports nothing at import time; torch is imported only by
:mod:`owdl_mesh.perception.gcn`.
"""

"""Tools for rehearsing deployments, not used by the pipeline itself.

- :mod:`owdl_mesh.testing.netem`: a user-space link emulator (delay, loss, cuts) between two
  network namespaces, at the IP level, for kernels without ``sch_netem``.
"""

__all__: list[str] = []  # nothing re-exported: import owdl_mesh.testing.netem itself

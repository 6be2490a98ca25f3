"""An example questioner plugin; the program itself is :mod:`owdl_farthest.farthest`."""

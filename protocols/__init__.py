"""The questioner programs that travel to teachers (installed as ``owdl_mesh.protocols``).

Each ``<name>.py`` here other than this file is one self-contained questioner: it imports
only the allow-list (``numpy``, ``math``, ``owdl_mesh.qkit``) and is shipped as source text.
"""

"""File input and output shared by every layer: atomic writes (``atomic``), streamed ``.npz``/``.npy`` arrays
(``npz_stream``), image reading and resizing (``images``) and header-only start-up checks (``image_headers``).

Nothing here imports torch or any other part of the package but ``endoufm.errors``.
"""

"""Reading the files a user names or the daemon stored: bounded reads (``limits``) and the
readers of file formats whose content the estimation core parses (``camera_file``: K.json).

The layer above the estimation core and below drivers, twin and daemon: it may import the core
(its errors and parsers), the core may not import it (the core does no file I/O,
tests/test_layering.py).
"""

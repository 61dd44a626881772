"""Video in and out: decoding, encoding and remuxing with PyAV (``io``) and
the threaded decode ∥ process ∥ encode loop (``pipeline``)."""

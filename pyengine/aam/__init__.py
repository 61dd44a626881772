"""The person-specific Active Appearance Model: the 68-point markup and the
canonical template (``landmarks``), shared geometry (``warp``), training and
the model file (``model``), face detection (``detect``), the project-out
inverse compositional fit with its numpy references and OpenCL wrappers side
by side (``fit``, ``opencl``) and tracking across frames (``track``)."""

"""What users run, built on :mod:`pyengine.engine` and the stages: the command
line (``cli``), benchmarks (``bench``), Ray batches (``batch``), annotation
from a clip (``annotate``), contact sheets (``sheet``), the demo (``demo``)
and the synthetic subjects (``synth``)."""

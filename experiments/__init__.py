"""The paper's experiments, one script each: ``python -m experiments.<name>``; ``python -m experiments all``."""

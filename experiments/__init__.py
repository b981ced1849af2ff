"""The paper's experiments, one script each.

``python -m experiments.<name>`` runs one; ``python -m experiments all`` runs them all.
"""

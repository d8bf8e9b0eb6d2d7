"""What fits return and checkpoints store (layer 4, below ``storage/`` and ``fitting/``): a
capacity search's record (``capacity_selection``) and a hidden-state sweep's result
(``sweep_result``).
"""

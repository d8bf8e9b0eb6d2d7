"""The model (layer 2): the HMM pytree and the public scoring functions (``hmm``), and a
fitted model's emission parameters in the data's units (``parameters``).
"""

"""The monitors' default feature sets, in a module without jax (the command line states them in its help).

DEFAULT_CROSS_FIT_SET: the evidence of a cross-fitted "2d" monitor unless told otherwise
(``cj.fit_monitor``, ``cj.fit_kfree_monitor``, ``cflow-jax monitor``): "auto", the set chosen per
task by nested cross-validation (``cflow_jax.monitor.feature_choice``: "contrast" unless another
candidate is clearly better on the monitor's own folds).
IN_SAMPLE_SET: the set of an in-sample or "1d" monitor, the thesis' two features (an
in-sample goal Gaussian has seen every training end point), and of the experiments' tables.
"""

DEFAULT_CROSS_FIT_SET = "auto"
IN_SAMPLE_SET = "thesis"

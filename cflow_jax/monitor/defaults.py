"""The monitors' default feature sets, in a module without jax (the command line states them in its help).

DEFAULT_CROSS_FIT_SET: the set of a cross-fitted "2d" monitor unless told otherwise
(``cj.fit_monitor``, ``cj.fit_kfree_monitor``, ``cflow-jax monitor``): "contrast" tied "goal_dims"
in macro-F1 on 10 report shapes x 4 near-miss families and adds the sequential alarm of its
log-likelihood ratio's CUSUM (docs/monitoring_paths.md).
IN_SAMPLE_SET: the set of an in-sample or "1d" monitor, the thesis' two features (an
in-sample goal Gaussian has seen every training end point), and of the experiments' tables.
"""

DEFAULT_CROSS_FIT_SET = "contrast"
IN_SAMPLE_SET = "thesis"

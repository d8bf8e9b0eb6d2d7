"""The monitors' default feature sets, in a module without jax (the command line states them in its help).

DEFAULT_CROSS_FIT_SET: what a cross-fitted "2d" monitor scores unless told otherwise
(``cj.fit_monitor``, ``cflow-jax monitor``, the experiments): "goal_dims" beat the monitor's own
choice ("auto") on shapes neither was tuned on (README, Monitoring).
IN_SAMPLE_SET: the set of an in-sample or "1d" monitor, the thesis' two features (an
in-sample goal Gaussian has seen every training end point).
"""

DEFAULT_CROSS_FIT_SET = "goal_dims"
IN_SAMPLE_SET = "thesis"

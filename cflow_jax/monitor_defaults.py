"""The monitors' default feature sets, in a module without jax (the command line states them in its help).

DEFAULT_CROSS_FIT_SET: the set of a cross-fitted "2d" monitor unless told otherwise
(``cj.fit_monitor``, ``cj.fit_kfree_monitor``, ``cflow-jax monitor``); the evidence that chose it
is in the README's Monitoring section.
IN_SAMPLE_SET: the set of an in-sample or "1d" monitor, the thesis' two features (an
in-sample goal Gaussian has seen every training end point), and of the experiments' tables.
"""

DEFAULT_CROSS_FIT_SET = "goal_dims"
IN_SAMPLE_SET = "thesis"

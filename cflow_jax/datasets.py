"""Datasets shipped with the library (``cj.datasets.lasa_keyframes``, ``cj.datasets.toy_clusters``,
``cj.datasets.arc_goal_keyframes``: a goal that is a set, not a point),
and own labelled executions in the container LASA comes in (``cj.datasets.load_labelled``)."""

from cflow_jax.data.arc_goal import ARC_CENTRE, ARC_HALF_ANGLE, ARC_RADIUS, arc_goal_distance, arc_goal_keyframes
from cflow_jax.data.io import load_labelled
from cflow_jax.data.lasa import LASA_SHAPES, NEAR_MISS_FAMILIES, LasaKeyframes, lasa_keyframes, lasa_time_steps, load_lasa_trajectories, split_by_demo, train_test_split
from cflow_jax.data.toy import TOY_GAP_REGION, gap_fraction, toy_clusters
from cflow_jax.data.ring_banana import ring_banana, ring_banana_log_likelihood

"""Demonstration data: the Demos container, file formats, PCA, LASA and toy datasets."""

from cflow_jax.data.demos import Demos
from cflow_jax.data.io import DemoTable, load_csv, load_npz, read_demos, save_csv, save_npz
from cflow_jax.data.lasa import LASA_SHAPES, NEAR_MISS_FAMILIES, LasaKeyframes, lasa_keyframes, lasa_time_steps, load_lasa_trajectories, split_by_demo, train_test_split
from cflow_jax.data.pca import PCA
from cflow_jax.data.toy import TOY_GAP_REGION, gap_fraction, toy_clusters

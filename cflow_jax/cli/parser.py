"""The ``cflow-jax`` command line's parser: the subcommands, their options and help texts.

Nothing heavy is imported: ``cflow-jax COMMAND --help`` and argument errors answer before jax
loads. The commands themselves are in ``cflow_jax.cli`` (``main``).
"""

from __future__ import annotations

import argparse

from cflow_jax.monitor.defaults import DEFAULT_CROSS_FIT_SET, IN_SAMPLE_SET
from cflow_jax.monitor.feature_sets import FEATURE_SETS as _FEATURE_SETS

# The model kinds of cflow_jax.experiments.models, written out so that parsing the command
# line imports nothing heavy (tests check that the two lists agree).
MODEL_KINDS = {
    "hmm": "Gaussian HMM, full covariances: closed-form EM, the fastest; the one to monitor with",
    "cflow": "C-FlowHMM: one RealNVP flow conditioned on the state, its capacity chosen on held-out "
             "demonstrations (about 10x the Gaussian HMM's fit time); for densities",
    "cflow-fixed": "C-FlowHMM at its config's own capacity (no search)",
    "cflow-thesis": "the thesis' C-FlowHMM: standard-normal base, fixed capacity",
    "cflow-mix": "C-FlowHMM with a 2-component Gaussian-mixture base per state (two clusters in one state)",
    "genhmm-2": "GenHMM baseline: a mixture of 2 unconditional RealNVP flows per state",
    "genhmm-5": "GenHMM baseline: a mixture of 5 flows per state",
}
DEFAULT_KIND = "hmm"
WHICH_KIND = (
    "Which kind: hmm (the default) to monitor executions: on LASA the C-FlowHMM ties it on every "
    "near-miss family measured, at about 10x the cost; cflow when the density of new demonstrations "
    "itself matters (it scored +0.20 nats per keyframe above the Gaussian HMM on held-out demos "
    "of 10 shapes with 2 demos each) or demonstrations are many."
)
REFERENCE_KINDS = ("hmmlearn", "knn-dtw", "kernel-ridge")
# The near-miss families of cflow_jax.data.near_miss, likewise (a test checks they agree).
NEAR_MISS_FAMILIES = ("truncation", "end_offset", "detour", "time_warp")
FEATURE_SETS = tuple(_FEATURE_SETS)  # cflow_jax.monitor.feature_sets: no jax


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks and ends every option's help with its default
    (options whose default is None or False say in words what happens)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or not action.option_strings or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)"


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not an integer >= 1")
    return value


def _wrapped(text: str, indent: str = "", first: str = "") -> str:
    import textwrap

    return textwrap.fill(text, width=100, initial_indent=first or indent, subsequent_indent=indent, break_on_hyphens=False)


def _kinds_help() -> str:
    width = max(map(len, MODEL_KINDS))
    lines = [_wrapped(text, " " * (width + 4), f"  {kind:<{width}}  ") for kind, text in MODEL_KINDS.items()]
    return "model kinds (--model):\n" + "\n".join(lines) + "\n\n" + _wrapped(WHICH_KIND)


def build_parser() -> argparse.ArgumentParser:
    """The ``cflow-jax`` parser; each subcommand sets ``command_name`` (what ``cli.main`` runs)."""
    from cflow_jax import cli

    parser = argparse.ArgumentParser(prog="cflow-jax", description=cli.__doc__, formatter_class=_HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name, **kwargs):
        return sub.add_parser(name, formatter_class=_HelpFormatter, **kwargs)

    p = command("demo", help="fit a Gaussian HMM on an embedded example and print its scores",
                description=_wrapped("Fits a Gaussian HMM (K = 4) on 12 embedded 2-D reach demonstrations and prints "
                                     "each one's scores: a check that the install works, in seconds."))
    p.set_defaults(command_name="demo")

    p = command("experiment", help="thesis experiments on the LASA handwriting demonstrations", epilog=_kinds_help(),
                description=_wrapped("Runs one of the thesis' experiments on LASA keyframe demonstrations (every model "
                                     "kind on the same splits, with the baselines a user would pick instead) and writes "
                                     "results.jsonl, results.json, table.md and figures to --out; --resume continues."))
    p.add_argument("name", choices=("monitoring", "multi-object", "transfer"),
                   help="monitoring (thesis 5.8.2), multi-object (5.8.3: two objects pooled) or transfer (5.8.4)")
    p.add_argument("--full", action="store_true", help="the thesis-sized protocol (K = 3..9, 5 repeats, more shapes)")
    p.add_argument("--out", help="output folder (default results/NAME)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run, skipping finished work")
    p.add_argument("--shapes", nargs="+", help="LASA shapes; pool several as A+B")
    p.add_argument("--models", nargs="+", metavar="KIND",
                   help=f"monitoring: model kinds among {', '.join((*MODEL_KINDS, *REFERENCE_KINDS))} (knn-dtw: 1-NN with "
                   "dynamic time warping on the labelled training executions; kernel-ridge: MiniRocket-style random "
                   "convolution kernels with a ridge classifier; neither fits a goal model); transfer: rows of "
                   "the table, e.g. 'state traversal' 'hmm target only' (default: the protocol's)")
    p.add_argument("--num-states", nargs="+", type=_positive_int, help="values of K")
    p.add_argument("--repeats", type=_positive_int, help="random splits per shape (default: the protocol's)")
    p.add_argument("--no-cross-fit", action="store_true", help="skip the cross-fitted monitors")
    p.add_argument("--one-at-a-time", action="store_true",
                   help="monitoring: run one unit at a time (default: the model kinds side by side, one per core; same numbers)")
    p.add_argument("--feature-set", choices=FEATURE_SETS + ("auto",),
                   help=f"monitoring and transfer: the features of every monitor of the tables (default: '{IN_SAMPLE_SET}', the "
                   f"thesis' two, so that the tables compare with the thesis; '{DEFAULT_CROSS_FIT_SET}' is the default of a "
                   "cross-fitted cj.fit_monitor and of cflow-jax monitor), or (monitoring only) 'auto' (each cross-fitted "
                   "monitor chooses its set on out-of-fold training features)")
    p.add_argument("--families", nargs="+", choices=NEAR_MISS_FAMILIES, metavar="FAMILY",
                   help=f"monitoring: near-miss families to report (default all: {' '.join(NEAR_MISS_FAMILIES)}); "
                   "transfer: the one family of the monitors' negatives (default truncation)")
    p.add_argument("--pairs", nargs="+", help="transfer: SOURCE:TARGET shape pairs")
    p.add_argument("--target-demos", nargs="+", type=_positive_int, help="transfer: numbers of target training demos (default 1 2 3)")
    p.add_argument("--train-demos", type=_positive_int, metavar="N",
                   help="monitoring, multi-object: training demos per shape, 1 to 6 of its 7, 2 or more when cross-fitting "
                   "(default 2, the thesis' 30 %%)")
    p.set_defaults(command_name="experiment")

    p = command("fit", help="fit a model on demos in a .npz or .csv file and save it", epilog=_kinds_help(),
                description=_wrapped("Fits a goal model on the demos of a file (in a labelled file, its successes) and "
                                     "saves it. A flow that chooses its capacity holds out whole demonstrations (the "
                                     "group column, else each demo_id)."))
    p.add_argument("--data", required=True, help="demos; in a labelled file only the label 1 (success) rows are used")
    p.add_argument("--model", default=DEFAULT_KIND, choices=tuple(MODEL_KINDS), help="the model kind, see below")
    p.add_argument("--num-states", type=_positive_int, default=5, help="hidden states K")
    p.add_argument("--max-iters", type=_positive_int, help="cap on EM iterations (default: the kind's own)")
    p.add_argument("--seed", type=int, default=0, help="the fit's key (kept in the checkpoint: monitor refits with it)")
    p.add_argument("--out", required=True, help="checkpoint directory (checked before fitting)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out")
    p.add_argument("--progress", action="store_true",
                   help="a progress bar of EM iterations (its program is not kept in the compilation cache)")
    p.set_defaults(command_name="fit")

    p = command("score", help="log-likelihood, terminal probability and Viterbi path of each demo",
                description=_wrapped("Scores the demos of a file with a saved goal model (--model) or a saved monitor "
                                     "(--monitor, which adds each demo's verdict, p(success) and margin): log-likelihood, "
                                     "per keyframe, terminal probability and the Viterbi path."))
    p.add_argument("--model", help="checkpoint of the goal model (cflow-jax fit)")
    p.add_argument("--monitor", help="a saved monitor (cflow-jax monitor --save): scores with its model and adds its verdict")
    p.add_argument("--data", required=True, help="demos to score (.csv or .npz, the model's feature columns)")
    p.add_argument("--csv", help="also write the scores to this CSV file")
    p.set_defaults(command_name="score")

    p = command(
        "monitor",
        help="fit a success monitor (cross-fitted by default) and classify test demos",
        description=_wrapped(
            "Fits a success / failure monitor on the model's features of training successes and failures, "
            "cross-fitted by default: each training demonstration (its group column, else its demo_id) is scored by a "
            "model refitted without it, with the key the model was fitted with. Then classifies the test demos "
            "(p_success, margin, p_value; --verbose adds every feature the verdict is made on) and, if they are labelled, "
            "prints the macro-F1."),
    )
    p.add_argument("--model", help="checkpoint of the goal model (cflow-jax fit)")
    p.add_argument("--monitor", help="with --stream: a saved monitor (cflow-jax monitor --save)")
    p.add_argument("--stream", action="store_true",
                   help="judge keyframes piped to stdin one by one (CSV values per line, a blank line ends an execution); "
                   "one JSON line per keyframe: p_success, alarm, belief")
    p.add_argument("--bag", help="with --stream: replay this ROS 1 / ROS 2 bag instead of reading stdin (needs the ros extra)")
    p.add_argument("--topic", help="with --bag: the topic to replay (e.g. /ee_pose)")
    p.add_argument("--fields", help="with --bag: comma-separated dotted fields of the message (default: the type's own, "
                   "e.g. pose.position.x,y,z of a PoseStamped)")
    p.add_argument("--keyframes",  # default: cflow_jax.data.keyframes.DEFAULT_KEYFRAME_METHOD (numpy-free parsing)
                   help="with --bag: which messages become keyframes, 'pauses' (the default: where the motion pauses) or 'every:N'")
    p.add_argument("--train", help="one labelled file: label 1 = successes (positives), 0 = failures (negatives)")
    p.add_argument("--positives", help="successful training demos (instead of --train)")
    p.add_argument("--negatives", help="failed training demos, or 'reversed' for the reversed positives")
    p.add_argument("--features", choices=("2d", "1d"), default="2d",
                   help="2d: logistic regression on every feature of the set; 1d: a threshold on the thesis score")
    p.add_argument("--feature-set", choices=FEATURE_SETS + ("auto",),
                   help="monitoring features: the thesis' two, 'predictive' (+3 that localise a deviation), "
                   "'goal' (+ the goal log-likelihood of the last keyframe), 'goal_dims' (+ the same by "
                   "dimension), 'all', 'path' (+ where the execution leaves the success path and the goal under the model's own "
                   "density), 'contrast' (+ the log-likelihood ratio against a model of the negatives), 'dtw' (+ the time-warped "
                   "distances to the training successes and failures), 'every', or 'auto' ('contrast' unless another set "
                   "is clearly better on cross-fitted folds); "
                   f"default: '{DEFAULT_CROSS_FIT_SET}' when cross-fitted with --features 2d, else '{IN_SAMPLE_SET}'")
    p.add_argument("--no-cross-fit", action="store_true", help="fit the classifier on in-sample features")
    p.add_argument("--num-folds", type=_positive_int, help="cross-fit folds (default: leave one demonstration out)")
    p.add_argument("--seed", type=int,
                   help="key of the cross-fit refits (default: the seed the model was fitted with, kept in its checkpoint)")
    p.add_argument("--test", help="demos to classify (labels in the file, if any, give the F1)")
    p.add_argument("--verbose", action="store_true", help="print every feature the verdict is made on beside it")
    p.add_argument("--progress", action="store_true", help="show a progress bar over the cross-fit's folds (one refit each)")
    p.add_argument("--csv", help="also write the whole table (every feature) to this CSV file")
    p.add_argument("--save", help="save the fitted monitor (with its model and fold models) here, for score --monitor")
    p.add_argument("--overwrite", action="store_true", help="replace an existing monitor checkpoint at --save")
    p.set_defaults(command_name="monitor")
    return parser

"""Named presets of the trainers: the product's defaults, the text's choices, the authors' code.

    airloc train agent  DATASET --embedder CKPT --preset default|thesis|authors-code [any other flag]
    airloc train global DATASET --preset default|thesis|authors-code [any other flag]

`default` is the trainer's `Args` dataclass as it stands. `thesis` sets what the text of the
work describes, `authors-code` what the authors' released code (aleksispi/airloc, the run
config of their released agent) does. A preset only changes the defaults: a flag given on the
command line always wins over it (model/train/cli.py sees which flags were given). The preset's
name is a field of the Args, so it is in the run's args.json and in every checkpoint's
`train_args`; the checkpoint's meta["preset"] also names the settings that were set otherwise
than the preset says (`airloc checkpoint info` prints both).

Every setting where the three may differ is one `Point` below, with where each value comes
from and what is measured about it. The presets are built from these points, and so is
docs/deviations.md (`airloc train deviations --out docs/deviations.md`, model/train/deviations.py;
a test regenerates it and compares).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

PRESET_NAMES = ("default", "thesis", "authors-code")


class _Unstated:
    """A point the text (or the code) says nothing about, or that does not apply to it: its
    preset keeps the product's default there."""

    def __repr__(self) -> str:
        return "UNSTATED"


UNSTATED = _Unstated()

# The released run's config, the file the authors' code reads its settings from.
RUN_CONFIG = "logs/2022-06-23_08-29-00-213310_residual_nosemseg_seed0/config.py"


@dataclass(frozen=True)
class Point:
    trainer: str          # "agent" (ReinforceArgs) or "global" (GlobalArgs)
    field: str            # the Args field
    thesis: Any           # the text's value, or UNSTATED
    thesis_source: str
    code: Any             # the authors' released code's value, or UNSTATED
    code_source: str
    effect: str           # what is measured about it here (validation first), with its source


POINTS: tuple[Point, ...] = (
    # -- the agent (airloc train agent, model/train/reinforce.py) ---------------------------------
    Point("agent", "freeze_embedder",
          False, "the embedder is fine-tuned throughout RL; a frozen embedder is the text's ablation",
          True, f"{RUN_CONFIG}: RL_freeze_patch_embedder = True; the released agent's patch_emb.* equal the "
                "released embedder bit for bit and its info.json counts 536,584 trainable parameters, the "
                "LSTM and head only (WEIGHTS.md section 1)",
          "validation, the 12,000-step schedule, dense games: fine-tuned throughout RL (`--fine-tune "
          "--embedder-lr 1e-4`, `airloc-fine-tune-rl.pt` and `-seed1.pt` to `-seed4.pt`) 73.5 ± 1.3 % over 5 "
          "seeds against 75.7 ± 0.9 for the 5 frozen `airloc-12k` seeds, -2.2 points (95% CI over source images "
          "-3.8 to -0.7, over areas -4.4 to -0.1); fixed list 72.8 ± 1.4 against 73.6 ± 2.6 "
          "(docs/results/ablations-val.md): a small loss, at ~8x the training time (no embedding cache); with the "
          "embedder at the agent's lr 1e-3 one seed scored 0.44-0.55 over 4 flips at steps "
          "1,000-3,250 against the frozen seeds' 0.66-0.75 (stopped). Trained from scratch with the agent "
          "(`airloc-embedder-scratch.pt`, `-seed1.pt` to `-seed4.pt`): 36.9 ± 18.3 % dense over 5 seeds, -38.8 "
          "points (95% CI -43.2 to -32.5); seed 1 collapsed to one move at step 250 (4.8 %), the other four "
          "40.7-49.3 %. The one earlier fine-tuned checkpoint, "
          "`airloc-fine-tuned.pt`, is another setting: 600 steps at lr 1e-4 after the frozen seed-0 run took "
          "validation from 78.1 to 72.4 % (4 flips) (docs/training.md)"),
    Point("agent", "reward",
          "simple", "simple reward: +3 on reaching the goal, -1 otherwise; the text found it best",
          "per_step_goal", f"{RUN_CONFIG}: RL_reward_step = -1 on every move, RL_reward_goal = 3 added to it on "
                           "the move that reaches the goal, RL_reward_failed = 0 (utils/agent_utils.py, get_reward)",
          "validation, 12,000-step schedule, 5 training seeds each, dense games: simple 72.9 ± 1.9 % against "
          "per_step 75.7 ± 0.9 %, -2.8 points (95% CI -5.0 to -1.4), fixed list 73.5 ± 2.5 against 73.6 ± 2.6; "
          "complex 74.7 ± 1.1 % dense, -1.0 points (-3.4 to +0.5) (docs/results/ablations-val.md, \"Seeds\"), why per_step "
          "is the default; seed 0 alone: 4 flips per_step 76.0 %, simple 77.2 %, "
          "complex 76.5 %; test 69.3 / 68.2 / 71.6 % (docs/training.md, docs/results/dubai-test.md). "
          "The authors' per_step_goal, 5 seeds: 75.3 ± 0.6 % dense, -0.4 points (95% CI -1.5 to +1.4), fixed "
          "list 74.1 ± 2.6: no difference these runs can show (`airloc-reward-step-goal*`, not committed; "
          "docs/results/deviations-val.md)"),
    Point("agent", "lr",
          1e-4, "Adam, learning rate 1e-4",
          1e-4, f"{RUN_CONFIG}: RL_learning_rate = 1e-4, Adam (training/train_agent.py)",
          "validation (4 flips) after 1,000 / 2,000 / 4,000 steps, per_step reward: 61.3 / 65.1 / 68.0 % at "
          "1e-4, 66.3 / 68.5 / 73.7 % at 1e-3 (docs/training.md, \"The schedule\"); on the reference schedule on "
          "embedder-24k, one seed at 1e-4 with no drop (`--lr 1e-4 --lr-drop 1`) had its best validation over 4 "
          "flips at 0.734 up to step 6,750 of 12,000 (stopped there: the machine restarted and its run folder "
          "was lost), where two lr-1e-3 seeds had already reached 0.791 (seed 1, step 6,500) and 0.785 (seed 4, "
          "step 5,500): why the default and every committed agent use 1e-3"),
    Point("agent", "lr_drop",
          1.0, "one learning rate throughout",
          1.0, "training/train_agent.py steps Adam at RL_learning_rate throughout; no schedule",
          "validation, the 12,000-step schedule at lr 1e-3, 5 training seeds each, dense games: one learning "
          "rate throughout (`--lr-drop 1`, `airloc-no-lr-drop*`, not committed) 74.1 ± 1.2 % against 75.7 ± 0.9 % "
          "with the 10x drop after 75 % of the steps (`airloc-12k*.pt`), -1.6 points for no drop (95% CI over "
          "source images -2.6 to -0.4), a little at every distance (80.6 / 67.2 / 73.5 / 75.2 against 82.6 / "
          "69.6 / 74.2 / 76.5 %); fixed list 74.0 ± 2.9 against 73.6 ± 2.6 (docs/results/deviations-val.md). "
          "The 30,000-step schedule drops after 80 %"),
    Point("agent", "position_freq",
          "power", "position encoding frequencies 1/100^(2i/d); here d = 128, the width of one axis's code",
          "exp", "frequency exp(-0.01 j) for even column j of each axis's 128 values (WEIGHTS.md section 3)",
          "validation, the reference schedule on embedder-24k, dense games: the text's frequencies 77.3 / 77.4 % "
          "(2 training seeds, `airloc-emb24k-pepower-seed0..1`, not committed) against 77.8 ± 1.1 % (5 seeds, "
          "`airloc-emb24k-seed0..4`), -0.5 points (95% CI over source images -2.8 to +1.0): no difference these "
          "runs can show; by distance 85.6 / 73.0 / 73.8 / 76.9 against 83.5 / 71.6 / 78.5 / 77.6 %; fixed list "
          "77.3 against 79.9 % (docs/training.md, \"Levers\"). Without any position encoding: 48.1 % against "
          "76.0 % (`airloc-no-position.pt`)"),
    Point("agent", "position_index",
          UNSTATED, "not stated; the preset keeps the cell's row and column",
          "pixel_over_patch", "index trunc(52 * cell / 48): equal to the cell for cells -4..11 (WEIGHTS.md section 3)",
          "validation, the 12,000-step schedule, 5 seeds, dense games: 75.3 ± 2.2 % (`airloc-pos-pixel`, not "
          "committed) against 75.7 ± 0.9 % (`airloc-12k`), -0.4 points (95% CI -1.6 to +0.8; seed 0 alone +1.0); "
          "on 5 x 5 it changes only cells 5 or more off the area: no difference (docs/results/deviations-val.md)"),
    Point("agent", "position_table",
          UNSTATED, "not stated; the preset computes the code for any position",
          29, "codes looked up in a 29-row table, negative indices counted from its end (row -1 is table row 28; "
              "WEIGHTS.md section 3)",
          "validation, the 12,000-step schedule, 5 training seeds each, dense games: the 29-row table "
          "(`--position-table 29`, `airloc-pos-table*`, not committed) 74.0 ± 2.5 % against 75.7 ± 0.9 % with "
          "codes computed (`airloc-12k*.pt`), -1.7 points (95% CI over source images -2.8 to -0.4), most at "
          "distance 1 (78.3 against 82.6 %); its seed 0 alone was +1.5 (+0.4 to +3.2); fixed list 75.8 ± 1.2 "
          "against 73.6 ± 2.6 (docs/results/deviations-val.md). On the imported weights, clamping instead of "
          "wrapping changes forced-probe probabilities by up to 0.88 (WEIGHTS.md section 3)"),
    Point("agent", "logits_in_input",
          False, "the LSTM reads the 256-d embedding (plus position code) only",
          True, "LSTM input [embedding + position ; the embedder's 8 logits], 264 values: rnn.weight_ih_l0 is "
                "[1024, 264] (WEIGHTS.md section 2)",
          "validation, the reference schedule on embedder-12k, 5 training seeds each, dense games: the LSTM on "
          "the embedding only 75.1 ± 3.1 % (`airloc-emb12k-nologits-seed0..4`, not committed) against 77.5 ± 1.1 % "
          "with the 8 logits in its input (`airloc-emb12k*.pt`), -2.3 points (95% CI over source images -4.6 to "
          "+0.3, over areas -4.2 to -0.6), lost near the goal (80.8 / 65.8 % at distances 1 / 2 against 84.3 / "
          "70.4; 74.7 / 79.3 against 76.7 / 78.4 at 3 / 4); fixed list 77.2 ± 3.2 against 78.1 ± 3.8 "
          "(docs/training.md, \"Levers\")"),
    Point("agent", "residual",
          False, "move probabilities softmax(fc(h)); no residual",
          True, f"{RUN_CONFIG}: EE_residual = True; probabilities softmax(fc(h) + l) (WEIGHTS.md section 2)",
          "validation, 12,000-step schedule, 5 seeds each: dense 71.2 ± 1.6 % without (`airloc-no-residual*.pt`) "
          "against 75.7 ± 0.9 % with (`airloc-12k*.pt`), +4.5 points for the residual (95% CI +1.4 to +5.8), "
          "6.6 at distance 1 and 3.4-4.4 at 2-4; fixed list 72.7 ± 2.6 against 73.6 ± 2.6 %; test list 65.5 ± 2.0 against "
          "69.4 ± 2.7 % (docs/results/ablations-val.md, docs/results/dubai-test.md)"),
    Point("agent", "norm_group",
          "current", "returns normalised within groups of the same distance left to the goal",
          "current", "utils/agent_utils.py, normalize_grid: groups by the distance of each move's cell to the goal",
          "validation, 12,000-step schedule, 5 seeds each: dense 73.5 ± 1.0 % by the distance left "
          "(`airloc-norm-current*.pt`) against 75.7 ± 0.9 % by the initial distance (`airloc-12k*.pt`), +2.2 "
          "points for the initial distance (95% CI +0.1 to +3.0); fixed list 72.1 ± 2.7 against 73.6 ± 2.6 %; "
          "test list 69.8 ± 1.7 against 69.4 ± 2.7 % (docs/results/ablations-val.md, docs/results/dubai-test.md)"),
    Point("agent", "norm_cap",
          UNSTATED, "not stated; the preset keeps one group per distance",
          6, "normalize_grid: one group for each distance 1..5 and one for every distance above 5",
          "validation, the 12,000-step schedule, 5 seeds, dense games, with the distance-left grouping it "
          "applies to: 74.7 ± 1.6 % capped (`--norm-group current --norm-cap 6`, `airloc-norm-cap`, not "
          "committed) against 73.5 ± 1.0 % uncapped (`airloc-norm-current`), +1.1 points (95% CI -0.3 to +2.4; "
          "seed 0 alone -0.5): no clear difference (it changes only moves 6 or more cells from the goal, off the "
          "area) (docs/results/deviations-val.md)"),
    Point("agent", "difficulty",
          "pairs", "training games drawn uniformly over (start, goal) pairs",
          "pairs", "utils/training_utils.py and utils/utils.py, get_random_crops: start uniform over the 25 cells, "
                   f"goal uniform over the other 24 (RL_max_start_goal_dist = 8 spans the grid; RL_init_diff = None "
                   "in the run config), i.e. uniform over the 600 ordered pairs",
          "validation, the reference schedule on embedder-12k, 5 training seeds each, dense games: pairs 75.2 ± "
          "2.2 % (`airloc-emb12k-pairs-seed0..4`, not committed) against uniform 77.5 ± 1.1 % (`airloc-emb12k*.pt`), "
          "-2.3 points (95% CI over source images -4.4 to +0.5, over areas -3.8 to -0.8), all of it at distance 4 "
          "(70.3 against 78.4 %; 84.8 / 70.0 / 75.5 against 84.3 / 70.4 / 76.7 at 1-3); fixed list 77.1 ± 3.4 "
          "against 78.1 ± 3.8 (docs/training.md, \"Levers\"). Uniform over pairs, difficulties 1..4 are 24 / 32 / "
          "28 / 16 % of the games (144 / 192 / 168 / 96 of the 600 ordered pairs) against 25 % each"),
    Point("agent", "off_area_fill",
          UNSTATED, "not stated; the preset keeps black",
          "mean", "the crop pads the normalised area with zeros: an off-area patch is the mean colour, exactly 0 "
                  "after normalisation (WEIGHTS.md section 5)",
          "validation, the 12,000-step schedule, 5 training seeds each, dense games: the mean colour "
          "(`--off-area-fill mean`, `airloc-off-mean*`, not committed) 73.9 ± 1.8 % against 75.7 ± 0.9 % black "
          "(`airloc-12k*.pt`), -1.8 points for the mean colour (95% CI over source images -3.1 to -0.5); fixed "
          "list 74.4 ± 2.2 against 73.6 ± 2.6 (docs/results/deviations-val.md). On the imported weights, black "
          "instead changes forced-probe probabilities by up to 0.99 (WEIGHTS.md section 5)"),
    # -- the Global baseline (airloc train global, model/train/global_offsets.py) -----------------
    Point("global", "jumps",
          "all", "Global chooses among all 80 relative offsets, most of which leave the area",
          UNSTATED, "not in the released code: it has the 80-way relative-offset label (doerchnet/utils.py, "
                    "get_label with dim = 80) but no Global agent",
          "validation, the fixed list, at the kept step of `checkpoints/dubai/global.pt`: 15.1 % with the jumps "
          "that land inside, 9.3 % choosing among all 80 (its meta val_acc and val_acc_unmasked)"),
)

# The Args class of each trainer that takes presets.
TRAINER_OF = {"ReinforceArgs": "agent", "GlobalArgs": "global"}


def points(trainer: str) -> list[Point]:
    return [p for p in POINTS if p.trainer == trainer]


def preset_values(cls, name: str) -> dict[str, Any]:
    """The fields that preset `name` sets for the trainer whose Args class is `cls` (default: none)."""
    if name not in PRESET_NAMES:
        raise ValueError(f"unknown preset {name!r}: choose one of {', '.join(PRESET_NAMES)}")
    trainer = TRAINER_OF.get(cls.__name__)
    if trainer is None or name == "default":
        return {}
    values = {}
    for p in points(trainer):
        v = p.thesis if name == "thesis" else p.code
        if v is not UNSTATED:
            values[p.field] = v
    return values


def make_args(cls, given: dict[str, Any]):
    """`cls` from the values given explicitly (command-line flags, keyword arguments) over the
    values of the preset `given["preset"]` names, over the dataclass defaults."""
    name = given.get("preset", _default(cls, "preset"))
    return cls(**{**preset_values(cls, name), **given})


def args(cls, preset: str = "default", **given):
    """In Python: `args(ReinforceArgs, "thesis", dataset=..., embedder=..., lr=1e-3)`."""
    return make_args(cls, {**given, "preset": preset})


def record(a) -> dict:
    """What a checkpoint's meta["preset"] holds: the preset's name and every setting of its
    points that is not what the preset says (given explicitly)."""
    cls = type(a)
    trainer = TRAINER_OF.get(cls.__name__)
    name = getattr(a, "preset", "default")
    want = preset_values(cls, name)
    other = {}
    for p in points(trainer) if trainer else []:
        expected = want.get(p.field, _default(cls, p.field))
        if getattr(a, p.field) != expected:
            other[p.field] = getattr(a, p.field)
    return {"name": name, "set_otherwise": other}


def describe(meta_preset: dict) -> str:
    """One line for `airloc checkpoint info`."""
    other = meta_preset.get("set_otherwise") or {}
    shown = ", ".join(f"{k}={v!r}" for k, v in other.items())
    return f"{meta_preset.get('name', 'default')}" + (f" (set otherwise: {shown})" if shown else "")


def _default(cls, name: str):
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
            raise KeyError(f"{cls.__name__}.{name} has no default")
    raise KeyError(f"{cls.__name__} has no field {name}")

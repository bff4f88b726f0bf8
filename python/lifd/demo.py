"""The main job behind ``lifd demo``: demos, the Staged schedule, closed-loop evaluation, a report.

Phases, each a small function writing into its own folder under the run folder ``out``; a
finished phase records itself in ``out/phases.json`` and is skipped when the same command runs
again into the same folder (the training stages also resume mid-way from their checkpoints):

1. ``data``: scripted-expert demos of the scale's task(s) (`lifd.data.generate`) in ``demos/``,
   UR5e ones recorded with the scale's DART noise (``DemoScale.action_noise``);
2. ``prepare``: the training store ``train-demos/``: the demos in the network's action coding
   (`lifd.do.actions`; UR5e ``tcp_relative``: the position relative to the current TCP position,
   the proprioception's rotation vector in one hemisphere; MetaWorld's actions are already
   deltas and stay ``absolute``);
3. ``look``, ``teacher``, ``imagine``, ``policy``: the four Staged stages (`lifd.train`), in
   ``train/<stage>/``, with the shared feature caches in ``train/cache/`` (holding the scale's
   occluded copies of the demos, ``DemoScale.occluded_copies``);
4. ``model``: the stages' weights assembled into one `lifd.model.LifdModel` folder ``model/``;
5. ``eval``: matched-seed closed-loop rollouts of the trained policy, the scripted expert and
   the trivially bad baselines (`HoldPolicy`, `RandomPolicy`), SCI against the frozen teacher,
   and the policy again under one level of random square occlusion (``eval/``);
6. ``report``: ``report.md``, ``report.json`` and ``plots/*.png``.

The model's config records the coding and the demonstrated gripper commands (its gripper output
snaps to them), so `lifd eval`, `lifd deploy` and `LifdPolicy` act in environment units.

What we measured at the default scale (OM, 60 demos, scene ``plain``, 2 quiet cores, December
2026): 16.6 min in all (data 1.4, training 10.5 of which Imagine 6.6, evaluation 4.7); the
trained policy does not succeed closed-loop (0/10; hold 0/10, random 0/10, expert 10/10).
Ridge probes of the block's grasp position (x/y error, held-out episodes, episode-wise 5-fold;
the mean predictor errs 4.3/7.8 cm) follow the information down the pipeline:

- scene ``plain`` (fixed lighting, no distractors) is what lets a 60-demo dataset carry it:
  the anchor view's LST 1.3/1.8 cm (``full``: 2.3/3.8) and the teacher's S* 1.3/2.3 cm
  (``full``: 3.8/5.1);
- the flow loses most of it: after 400 steps at lr 1e-3 its field barely used the condition
  (held-out RF loss at u = 0 with the right / a shuffled condition 1.55 / 1.57) and its
  samples carried nothing (4.4/7.3 cm). Four (u, X_0) draws per target
  (``imagine.flow_draws``), lr 3e-3 and 1000 steps make it use the condition (0.93 / 1.35)
  and its samples carry the block 3.4/4.1 cm;
- closed loop the policy still misses: on held-out seeds its TCP came no nearer the block than
  1.8-8 cm and it closed the gripper at the wrong time; on seed 1000 (400 Imagine steps) x was
  right to 1 mm while y, the policy camera's depth axis, was 6.4 cm off, so it descended
  beside the block and never closed (the demos close after two still steps at the grasp
  height, a state the policy never reached).

Unsnapped, a first gripper command of 0.52 (for 0.647) read back as "holding" and made it
close at once (hence `policy.gripper_levels`).

December 24, on a 2-core AMD EPYC (about five times the earlier machine's speed on this job):
3.7 min in all (data 0.2, training 2.3 of which Imagine 1.5, evaluation 1.1); lifd 0/10,
occluded 0/10, hold 0/10, random 1/10 (it knocked the block out of the bowl), expert 10/10.
What changed and what we measured:

- behaviour cloning itself was the first wall: a policy cloned from the same 60 demos but given
  the true block, bowl and spot poses instead of an image succeeded on 0/20 episodes. The
  experts' settling waits repeated one observation with different next actions, and an L1
  gripper output near the grasp stayed at the median "open" (0.6 at the demos' own grasp steps).
  The experts now close on arrival and lift once held (`lifd.envs.ur5e.experts`), and the head
  scores the gripper levels with cross-entropy (`lifd.do.policy`): 13/20 for that privileged
  policy;
- the trained policy now closes at the grasp height, but 2-16 cm beside the block: it travels
  toward the demos' mean grasp point and stops short. Probes at step 10 (x/y cm; mean predictor
  4.3/7.7): LST 1.1/1.5, Ŝ 2.6/2.6 after 1000 Imagine steps and 0.9/1.5 after 3000 (J = 4,
  w = 1.5; zero start noise, J = 10 or averaging 8 samples did not help), the Focus features
  1.4/2.1 after 3000. With 3000 Imagine steps and 8000 policy steps 2/10 succeeded, with 16000
  policy steps 0/10: within the noise of ten rollouts, so the scale stays as it is;
- per-feature batch normalisation of vec(Z_t) in the head gave no measurable change (dropped);
- it is closed-loop drift, not a train/deploy mismatch: fed a training demo's own recorded
  frames (live renders equal them bit for bit), the deployed policy's commands were within
  0.1-0.6 cm of the demo's on average with the gripper right on all but one step; run closed
  loop from the same reset it overshoots by ~0.5 cm per step from the first step on and ends
  4-18 cm from the block, also on training episodes. Neither 180 demos (Imagine 3000, policy
  8000 steps: 0/10) nor 1 cm of DART-style position noise while recording (0/10, with 3000 /
  8000 steps 0/10) changed that. The privileged policy acting on a block position off by a
  per-episode Gaussian error still succeeded 12/20 at 1 cm and 9/20 at 2 cm, so the Focus
  features' 1.4/2.1 cm would do: the policy does not learn to use them.

Later on December 24 (same machine) we followed the heading. In the demos the arm travels on a
straight line from its start to above the block, so the direction of the first step decides the
grasp; closed loop the policy's first steps point the demos' mean way, and from then on its own
TCP position (on another demo's line) tells it to continue. `lifd diagnose probe` (ridge probes
of the block's start position, Euclidean cm at steps 0 / 5 / 10; mean predictor 9.5) shows why:
the LST carries it (3.8 / 2.7 / 2.0) and the teacher's S* does (3.3 / 1.5 / 1.5), but Ŝ does not
(7.1 / 7.3 / 4.7) until the arm stands above the block, and the Focus features follow Ŝ
(7.4 / 7.2 / 5.0). Offline (a run with ``view_every`` 1, so S* exists at every step), a Do head
fed S* instead of Ŝ did no better than one fed nothing (held-out heading error over steps 0-8:
0.54 vs 0.57 cm per step through slots, 0.58 with
vec(S*) as it comes) until each feature was standardised with the training set's statistics
(vec(S*): 0.21; the LST: 0.26; Ŝ: 0.50). So two links are weak: Imagine at the start of an
episode, and the slots (standardised slot features of S*: 0.49; with the evaluation noise also
in training: 0.40). What did not move the closed-loop miss (~8 cm mean closest approach, 0/10):
the policy trained on S* through the slots and run with the teacher fed the seven rendered
views; masking the arm's position out of the proprioception; fixed slot noise; zero start noise;
DART noise with a reactive expert; a larger arm start jitter; S* targets at every step;
``imagine.position_scale`` 10; an auxiliary block-position head with the policy reading only it;
the Do head on standardised vec(S*), run with the teacher fed the rendered views (0/10, with
some runs leaving the workspace). What a state-based Do head makes of the same 60 demos, on the
same ten evaluation episodes: given the true block xy alone, 0/10 (closest approach 2.1 cm);
given block xy, block yaw, bowl xy and place xy, 5/10 (1.1 cm); given those eight numbers as a
ridge regression reads them off the first frame's LST, 1/10 (2.7 cm). With 180 demos: true
numbers 7/10, LST-read numbers **5/10** (random 1/10), while the trained LIFD policy stayed at
0/10 (closest approach 7.9 cm) and the probe of Ŝ at step 0 at 7.2 cm (LST 1.8, S* 1.9; mean
predictor 8.9). So at 180 demos the view carries enough to act on; what Imagine makes of it at
the start of an episode is what the policy lacks.

December 24, later (same machine), the scale of the tokens. The LST and the teacher's tokens are
a large per-token pattern shared by every scene plus a small part that says where things are;
Imagine and Focus now standardise each element with training statistics
(`lifd.imagine.model.Imagine.set_condition_statistics`,
`lifd.focus.slots.SceneReadout.set_scene_statistics`). With 180 demos, probes of Ŝ at steps
0 / 5 / 10 (Euclidean cm, mean predictor 8.9) went from 7.2 / 6.7 / 5.1 to 7.0 / 4.6 / 2.5, and
with 3000 Imagine steps to 4.4 / 3.2 / 1.7; the closed-loop mean closest approach from 7.9 cm to
5.3 (Focus standardised) and 3.7 (both), with still 0/10 (a 6000-step policy 1/10, like
random). At the default scale: 0/10, closest approach 8.5 -> 7.4 cm. A rollout traced step by
step (seed 1987618221): x right to a millimetre, y (the policy camera's depth axis) 3.3 cm off,
so the jaws came down on the bowl's near wall 2 cm above the grasp height and the policy waited
there (it closes only at the grasp height); under another noise seed y was 1.8 cm off and it
grasped, carried and placed the block. Per-axis probes at step 15 (x / y cm, 180 demos, 3000 Imagine
steps): LST 0.35 / 1.0, S* 0.42 / 0.58, Ŝ 0.89 / 1.2, Focus features 1.5 / 2.6 (8 slots:
1.3 / 2.0): the slots are now the link that loses the block's depth. The policy also overfits
(6000 steps: normalised training L1 0.24, held-out 1.12; 2000 steps: held-out 1.21). What did
not lift the closed loop off 0-1/10 (10 rollouts each): 360 demos (held-out L1 1.06, closest
approach 4.1 cm; 25 min while sharing the two cores with other runs), 6000 policy steps,
hidden layers of 512, weight decay 0.1 or 1, the evaluation's fixed slot noise in training, 8
or 16 slots, four Imagine draws per frame to train on, J = 1 or w = 0 at run time, masking the
arm's position out of the proprioception, and absolute action coding with the position masked.
Per-element scaling of the flow's targets (instead of one scalar) changed nothing measurable.
An auxiliary linear reconstruction of the standardised Ŝ from vec(Z_t) (weight 1; not the
paper's, whose slots learn from the policy loss alone) kept more of the block in the slots
(Focus at step 15: 1.0 / 1.6 cm) and still 0/10 with held-out L1 1.20: the Do head, not only
its input, is what fails to generalise from these demos. Neither did an auxiliary head on the
last hidden layer predicting the next five positions relative to the current TCP (action
chunks as an auxiliary target), nor a 16-wide linear bottleneck in front of the head (0/10
each). Over the ten evaluation episodes the TCP's offset from the block at its closest
approach is not a bias: -7 to +8 cm in x, -5.5 to +4.8 cm in y, about what a linear readout of
the Focus features achieves; a grasp needs about 1 cm, which the LST (0.45 / 1.0 cm at step 10)
and the teacher (0.4 / 0.6) carry and the completion and the slots at this scale do not pass on.
With 8000 Imagine steps (180 demos) the completion nearly does (Ŝ at step 10: 0.73 / 1.01 cm,
at step 0: 2.3 / 2.3) while the Focus features stay at 1.6 / 2.2 and the policy at 0/10
(closest approach 6.4 cm): the slots and the head are the links left.

December 24, evening (same machine), two changes that made the policy succeed at all:

- the expert put the block down at a spot drawn at random around the bowl
  (`lifd.envs.ur5e.sampling`), a direction no observation shows. A rollout traced after a good
  grasp lifted and then crept 0.2-0.3 cm per step in no clear direction until the step limit:
  the head's L1 answer to "where to" was the median of every direction. The expert now puts it
  down at a fixed offset from the bowl (``OM_PLACE_OFFSET``); the privileged policies above,
  which got the put-down spot among their eight numbers, never met this;
- action chunks (``policy.chunk`` 8, `lifd.do.policy`): the head predicts each step's action
  and the next seven, and the policy executes the mean of every prediction made for the
  current step (ACT's temporal ensembling). Closest approach (10 matched rollouts, 60 demos):
  7.4 -> 4.9 cm with the old put-down spot, 7.8 -> 6.8 cm with the new one; chunks of 16:
  6.6 cm.

Measured with both (10 matched rollouts; random 1/10, expert 10/10): 60 demos 1/10 (closest
approach 6.8 cm; the one success took 88 of 90 steps, lifting 0.1-0.3 cm per step where the
expert lifts 1 cm); 180 demos 3/10 (3.7 cm, 9.5 min with other work on the cores), the same
three episodes with fixed slot noise in training (3.5 cm), 4000 policy steps (3.3 cm) or
3000 Imagine steps (three others, 3.3 cm); with an auxiliary linear reconstruction of the
standardised Ŝ from vec(Z_t) 4/10. The failures are the same episodes across those variants,
the jaws 2-3 cm off the block in x and y, landing on its top edge or the bowl's wall: a bias
of the features of that scene, not noise of the rollout. 360 demos: 2/10 (4.7 cm, 14 min).

So the default scale is now 180 demos with 20 evaluation episodes (4 seeds x 5): 7.6 min in
all on a quiet machine (data 0.7, teacher 1.4, Imagine 1.8, policy 0.7, evaluation 2.8);
lifd 5/20 (25 ± 5 %, closest approach 4.6 cm), under 30 % occlusion 0/20 (13.5 cm), random
1/20, hold 0/20, expert 20/20. On the same model, 20 episodes: ``ensemble_decay`` 0.3
instead of 0.01 4/20; 16 slots (policy stage retrained) 3/20. With the slots' auxiliary
reconstruction loss (``focus.reconstruction_weight`` 1, now the default; ours): 6/20 (30 ± 6 %,
4.2 cm; the five episodes and one more), occluded 0/20. The report's bar (30 points above the
best trivial baseline) is not met.

December 24-25 (same machine). The failures sat where the block is nearest the arm (block x >
-51 cm: 0/6), and a traced one showed why: the first steps went the demos' mean way in x
(-0.2 cm per step where the expert went +0.2), the arm hovered 2 cm off and came down on the
bowl's wall, with no lateral correction, because no demo ever shows one. Three changes:

- the policy camera stands 0.74 m from the workspace, 42 degrees down (was the 1.17 m, 31
  degree ring of the training views; `lifd.envs.ur5e.world.FRONT_RADIUS`), so the workspace
  fills the image. Probes at step 0 (Euclidean cm): LST 1.8 -> 1.2, Ŝ 4.9 -> 2.8, Focus
  4.1 -> 2.2; closest approach 4.2 -> 3.5 cm, success unchanged (6/20, other episodes; the
  x > -51 ones still 0/6). 3000 Imagine steps on top: 5/20. J = 16 or w = 1 at probe time:
  no better;
- occluded copies (``train.occluded_copies`` 1, `lifd.train.cache.build_frames`; ours): each
  demo also enters Imagine and the policy with its images under a random gray square of
  U(0, 0.6) per step, toward the unmasked teacher's targets. 8/20 clean, and under 30 %
  occlusion 1/20 with the closest approach 4.0 cm (was 11-15);
- DART-style demos (``action_noise``, `lifd.data.generate.record_episode`): while the expert
  travels, the position sent is perturbed and the expert plans on from there, so the demos
  show the way back. With the copies, sigma 1 cm: 6/20 clean, 5/20 under 30 % occlusion
  (3.7 cm); sigma 2 cm (now the default): 9/20 clean (45 ± 17 %, 2.9 cm), **7/20 under 30 %
  occlusion** (35 ± 15 %, 2.9 cm); random 2/20, hold 0/20, expert 20/20.

Clean success on 60 matched episodes (12 seeds x 5, the demo's 20 first; `lifd eval`): copies
alone 25/60 (41.7 ± 6.7 %), with 1 cm DART 22/60 (36.7 ± 4.8 %), with 2 cm 21/60
(35.0 ± 7.0 %; random 3/60): the same within their errors, about 37 %, so the demo's 20
episodes read high for the default. DART's gain is under occlusion, so the default has both.
The demos with 2 cm noise are longer (57 steps on average, 47 without), and the copies double
the frames Imagine and the policy train on: 10.6 min in all on a quiet machine (data 1.1,
teacher 2.6, Imagine 2.5, policy 1.5, evaluation 2.8). Probes of the default model at step 0 /
5 / 10 (Euclidean cm; mean predictor 8.9): LST 1.2 / 1.5 / 1.6, S* 1.7 / 2.3 / 2.3, Ŝ 3.6 /
3.6 / 2.8, Focus 2.9 / 2.6 / 2.3 (coarser than without copies and noise, where Ŝ was 2.8 /
2.5 / 1.8, yet it succeeds more). A traced miss (seed 866323917): the jaws came down 1.3-2 cm
beside the block in x onto the bowl's wall, 3.8 cm above the grasp height, closed, lifted,
opened and tried again, three times, each time a little off; the policy now corrects
sideways on the way down (0.8 cm at the first landing), which no demo showed before DART.

December 25 (same machine, same model; only acting changes). Temporal ensembling weighed the
8 predictions made for a step nearly alike (``policy.ensemble_decay`` 0.01), so a correction
reached the arm averaged with seven older predictions. On the demo's 20 episodes, clean /
under 30 % occlusion: decay 0.01 9 / 7, 0.3 9 / 10, 1 11 / 12, 3 7 / 11. On 60 matched
episodes (`lifd eval`, 12 seeds x 5): decay 1 25/60 clean (41.7 ± 8.3 %) and 27/60 occluded
(45 %), against 21/60 and 20/60 with 0.01; the closest approach 2.7 cm. Decay 1 (weights 1,
0.37, 0.14, ...) is now the default. The guidance weight the scenes were trained with matters:
acting with w = 0 instead of 1.5 gave 1/20 and 0/20, w = 3 7/20 and 9/20. 300 demos instead
of 180 (decay 0.01): 6/20 and 7/20, no gain. E's LoRA adapters are folded into its weights
for acting now (``LifdModel.merge_adapters``): the same 9/20 and 7/20 on the old default,
the encoder 35 % faster per image. The default run (quiet machine, 10.2 min: data 1.0, teacher
2.4, Imagine 2.6, policy 1.4, evaluation 2.6): lifd 11/20 (55 ± 21 %, 2.4 cm), under 30 %
occlusion 12/20 (60 ± 22 %, 2.3 cm), random 2/20, hold 0/20, expert 20/20; the same episodes
as the fork above (training is deterministic).
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lifd.config import LifdConfig, apply_overrides, to_dict
from lifd.errors import ConfigError

__all__ = [
    "DEMO_TASKS",
    "SCALES",
    "DemoEnv",
    "DemoPolicy",
    "DemoResult",
    "DemoScale",
    "DemoSettings",
    "run_demo",
]

DEMO_TASKS: dict[str, tuple[str, ...]] = {"ur5e": ("OM",), "metaworld": ("reach-v3",)}
"""The task(s) the demo trains and evaluates, per suite."""


@dataclass(frozen=True)
class DemoScale:
    """How big a demo run is.

    Attributes:
        name: ``smoke`` or ``default``.
        demos: expert demos per task.
        look_steps: stage-1 steps (encoder adaptation), of ``look_batch`` scenes each.
        look_batch: scenes per stage-1 step.
        look_views: frames per stage-1 scene (the geometry heads make stage 1 the costliest per
            step on a CPU: one 4-frame scene takes seconds).
        teacher_steps: stage-2 steps.
        imagine_steps: stage-3 steps.
        policy_steps: stage-4 steps.
        batch_size: windows per step in stages 2-4.
        window: T, steps per training window of the recurrent stages.
        scene_steps: J of the scenes the policy trains on and acts with.
        seeds: evaluation seeds S.
        rollouts: rollouts N per task and seed.
        max_steps: rollout step limit (UR5e; the expert's OM demos take 45-54 steps).
        occlusion: the occluded fraction of the policy image in the occlusion arm.
        view_every: training views every k-th demo step.
        imagine_lr: peak learning rate of stage 3 (the other stages keep ``train.lr``): the
            flow needs more optimisation than a few hundred CPU steps at 1e-3 give it.
        scene: the UR5e nuisance variation of demos and rollouts (`lifd.envs.suite`): ``plain``
            (fixed lighting, no distractors) or ``full``; MetaWorld runs always use ``full``.
        action_noise: sigma [m] of the DART noise the UR5e demos are recorded with
            (`lifd.data.generate.GenerateConfig.action_noise`); MetaWorld demos have none.
        occluded_copies: occluded copies of each demo that Imagine and the policy train on
            (``train.occluded_copies``, `lifd.train.cache.build_frames`).
    """

    name: str
    demos: int
    look_steps: int
    look_batch: int
    look_views: int
    teacher_steps: int
    imagine_steps: int
    policy_steps: int
    batch_size: int
    window: int
    scene_steps: int
    seeds: int
    rollouts: int
    max_steps: int
    occlusion: float
    view_every: int = 5
    imagine_lr: float = 3e-3
    scene: str = "plain"
    action_noise: float = 0.0
    occluded_copies: int = 0


SCALES: dict[str, DemoScale] = {
    "smoke": DemoScale(
        name="smoke",
        demos=2,
        look_steps=1,
        look_batch=1,
        look_views=2,
        teacher_steps=2,
        imagine_steps=2,
        policy_steps=2,
        batch_size=2,
        window=4,
        scene_steps=2,
        seeds=1,
        rollouts=1,
        max_steps=12,
        occlusion=0.3,
        action_noise=0.02,
        occluded_copies=1,
    ),
    "default": DemoScale(
        name="default",
        demos=180,
        look_steps=4,
        look_batch=1,
        look_views=2,
        teacher_steps=150,
        imagine_steps=1000,
        policy_steps=2000,
        batch_size=16,
        window=8,
        scene_steps=4,
        seeds=4,
        rollouts=5,
        max_steps=90,
        occlusion=0.3,
        action_noise=0.02,
        occluded_copies=1,
    ),
}
"""The named scales of ``lifd demo --scale``."""


@dataclass(frozen=True)
class DemoSettings:
    """One demo run.

    Attributes:
        out: the run folder.
        scale: the scale.
        suite: ``ur5e`` or ``metaworld``.
        seed: seed of the demos, the training and the evaluation's base seed offset.
        config: the model config (the suite's proprio/action widths are set by the demo).
        workers: processes for demo generation and rollouts.
        language: the sentence encoder (``minilm``; ``hashed`` for machines without it).
        progress: show progress bars.
    """

    out: Path
    scale: DemoScale
    suite: str = "ur5e"
    seed: int = 0
    config: LifdConfig = field(default_factory=lambda: _tiny())
    workers: int = 2
    language: str = "minilm"
    progress: bool = True

    def __post_init__(self) -> None:
        """Check the suite, the seed, the worker count and the language encoder."""
        if self.suite not in DEMO_TASKS:
            raise ConfigError(f"--suite must be one of {sorted(DEMO_TASKS)}, got {self.suite!r}")
        for name, low in (("seed", 0), ("workers", 1)):
            value: object = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"--{name} must be an integer >= {low}, got {value!r}")
        if self.language not in ("minilm", "hashed"):
            raise ConfigError(f"language must be 'minilm' or 'hashed', got {self.language!r}")

    @property
    def tasks(self) -> tuple[str, ...]:
        """The suite's demo task(s)."""
        return DEMO_TASKS[self.suite]

    @property
    def scene(self) -> str:
        """The scene setting of demos and rollouts: the scale's on UR5e, ``full`` on MetaWorld."""
        return self.scale.scene if self.suite == "ur5e" else "full"

    @property
    def coding(self) -> str:
        """The network's action coding (`lifd.do.actions`): UR5e ``tcp_relative``."""
        return "tcp_relative" if self.suite == "ur5e" else "absolute"


def _tiny() -> LifdConfig:
    from lifd.config import preset

    return preset("tiny")


@dataclass(frozen=True)
class DemoPolicy:
    """The trained demo policy as a picklable `lifd.eval.policies.PolicyFactory`.

    Attributes:
        model: the model folder (its config carries the action coding).
        steps: J of the Imagine sampler.
        language: the sentence encoder it was trained with.
    """

    model: str
    steps: int
    language: str = "minilm"

    def __call__(self, env: object) -> Any:  # noqa: ANN401 - a lifd.eval.policies.Policy
        """The policy for one environment (noise seeded; re-seeded at every reset)."""
        del env
        from lifd.do.language import LanguageEncoder
        from lifd.policy.agent import LifdPolicy
        from lifd.policy.checkpoint import load_model

        model = load_model(self.model)
        backend: Any = self.language
        language = LanguageEncoder(model.config.policy, backend=backend)
        return LifdPolicy(model, steps=self.steps, language=language, seed=0)


@dataclass(frozen=True)
class DemoEnv:
    """`lifd.eval.envs.EnvSpec` with the demo's step limit in MetaWorld too (picklable).

    Attributes:
        spec: the environment recipe (UR5e takes ``max_steps`` itself).
        max_steps: the MetaWorld step limit (the benchmark's own is 500).
    """

    spec: Any
    max_steps: int

    def make(self, task: str) -> Any:  # noqa: ANN401 - a lifd.eval.envs.SuiteEvalEnv
        """A fresh environment for ``task``."""
        env = self.spec.make(task)
        if self.spec.suite == "metaworld":
            from lifd.envs.metaworld.env import MetaWorldEnv

            old = env.env
            env.env = MetaWorldEnv(env.task, replace(old.config, max_steps=self.max_steps))
            old.close()
            env.max_steps = self.max_steps
        return env


# --------------------------------------------------------------------------------------------
# Phases.
# --------------------------------------------------------------------------------------------


class _Phases:
    """``out/phases.json``: the finished phases with their seconds and results."""

    def __init__(self, out: Path, echo: Callable[[str], None]) -> None:
        self.echo = echo
        self.path = out / "phases.json"
        self.done: dict[str, dict[str, Any]] = (
            json.loads(self.path.read_text()) if self.path.is_file() else {}
        )

    def run(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        if name in self.done:
            self.echo(f"[demo] {name}: done before, skipped")
            done: dict[str, Any] = self.done[name]["result"]
            return done
        self.echo(f"[demo] {name} ...")
        start = time.perf_counter()
        result = fn()
        self.done[name] = {"seconds": time.perf_counter() - start, "result": result}
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.done, indent=1))
        os.replace(tmp, self.path)
        return result

    def seconds(self) -> dict[str, float]:
        return {k: float(v["seconds"]) for k, v in self.done.items()}


def _noise_note(s: DemoSettings) -> str:
    sc, parts = s.scale, []
    if sc.action_noise > 0 and s.suite == "ur5e":
        parts.append(f"recorded with {100 * sc.action_noise:g} cm DART noise")
    if sc.occluded_copies:
        parts.append(
            f"{sc.occluded_copies} occluded cop{'y' if sc.occluded_copies == 1 else 'ies'} each"
        )
    return "".join(f"; {p}" for p in parts)


def _config(s: DemoSettings) -> LifdConfig:
    from lifd.envs.suite import get_suite

    suite = get_suite(s.suite)
    sets = [
        f"policy.proprio_dim={suite.proprio_dim}",
        f"policy.action_dim={suite.action_dim}",
        f"train.seed={s.seed}",
        f"train.window={s.scale.window}",
        f"train.occluded_copies={s.scale.occluded_copies}",
        f"policy.action_coding={s.coding}",
    ]
    return apply_overrides(s.config, sets)


def phase_data(s: DemoSettings) -> dict[str, Any]:
    """Generate the demos into ``out/demos`` (resumed by `lifd.data.generate`)."""
    from lifd.data.generate import GenerateConfig, generate

    size = s.config.encoder.image_size
    cfg = GenerateConfig(
        suite=s.suite,
        tasks=s.tasks,
        demos=s.scale.demos,
        resolution=(size, size),
        view_every=s.scale.view_every,
        workers=min(s.workers, s.scale.demos),
        seed=s.seed,
        scene=s.scene,
        action_noise=s.scale.action_noise if s.suite == "ur5e" else 0.0,
    )
    summary = generate(cfg, s.out / "demos", progress=s.progress)
    if summary.failed:
        raise ConfigError(f"the expert failed demos {summary.failed}; try another --seed")
    from lifd.data.store import EpisodeStore

    with EpisodeStore.open(s.out / "demos") as store:
        lengths = [int(n) for n in store.lengths]
    return {"episodes": len(lengths), "steps": sum(lengths), "mean_length": float(np.mean(lengths))}


def phase_prepare(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Write ``out/train-demos``: the demos in the network's action coding (module doc)."""
    import shutil

    from lifd.data.store import EpisodeStore
    from lifd.do.actions import ActionCoding

    coding = ActionCoding(cfg.policy)
    src, dst = s.out / "demos", s.out / "train-demos"
    if dst.exists():
        shutil.rmtree(dst)
    with EpisodeStore.open(src) as store, EpisodeStore.create(dst, store.fields) as out:
        names = [f.name for f in store.fields]
        for i in range(len(store)):
            steps = {n: np.asarray(store.read(i, n)) for n in names}
            steps["proprio"], steps["action"] = coding.encode(steps["proprio"], steps["action"])
            out.begin_episode(store.meta(i))
            out.extend(steps)
            out.end_episode()
        count = len(store)
    return {"episodes": count, "action_coding": cfg.policy.action_coding}


def _train(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Shared keyword arguments of the recurrent stages."""
    from lifd.train.distributed import init_from_env

    root = s.out / "train"
    return {
        "encoder_path": root / "look" / "encoder.safetensors",
        "cache_dir": root / "cache",
        "batch_size": s.scale.batch_size,
        "window": s.scale.window,
        "language": s.language,
        "checkpoint_every": 100,
        "progress": s.progress,
        "where": init_from_env(),
    }


def phase_look(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 1: adapt the tiny encoder on procedural multi-view scenes."""
    from lifd.train.look import train_look

    run = train_look(
        cfg,
        s.out / "train" / "look",
        steps=s.scale.look_steps,
        batch_size=s.scale.look_batch,
        views=s.scale.look_views,
        held_out=1,
        checkpoint_every=100,
        progress=s.progress,
    )
    keys = ("loss", "depth_abs_rel", "rotation_error_deg")
    return {
        "before": {k: run.before.get(k) for k in keys},
        "after": {k: run.after.get(k) for k in keys},
    }


def phase_teacher(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 2: the teacher on the demos' training views (held-out episodes score it)."""
    import torch

    from lifd.train.parts import frozen_encoder, prepare_caches
    from lifd.train.teacher import train_teacher
    from lifd.train.windows import TrainData

    kw = _train(s, cfg)
    encoder = frozen_encoder(cfg, kw["encoder_path"])
    caches = prepare_caches(
        cfg,
        s.out / "train-demos",
        kw["cache_dir"],
        encoder,
        None,
        language=kw["language"],
        where=kw["where"],
        progress=s.progress,
    )
    data = TrainData(caches.frames, held_out=0.2, seed=cfg.train.seed)
    views = data.view_lst(caches.views)
    pool = torch.cat([views[int(e)] for e in data.train_episodes if int(e) in views])
    held_list = [views[int(e)] for e in data.held_out_episodes if int(e) in views]
    held = torch.cat(held_list) if held_list else pool
    run = train_teacher(
        cfg,
        s.out / "train" / "teacher",
        steps=s.scale.teacher_steps,
        batch_size=s.scale.batch_size,
        checkpoint_every=100,
        progress=s.progress,
        pool=pool,
        held_out_pool=[held],
    )
    return {"before": run.before, "after": run.after, "view_scenes": int(pool.shape[0])}


def phase_imagine(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 3: Imagine toward the frozen teacher's targets."""
    from lifd.train.imagine import train_imagine

    kw = _train(s, cfg)
    run = train_imagine(
        replace(cfg, train=replace(cfg.train, lr=s.scale.imagine_lr)),
        s.out / "train-demos",
        s.out / "train" / "imagine",
        teacher_path=s.out / "train" / "teacher" / "teacher.safetensors",
        steps=s.scale.imagine_steps,
        **kw,
    )
    return {"before": run.before, "after": run.after}


def phase_policy(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Stage 4: Focus and Do on the frozen Imagine's scenes."""
    from lifd.train.policy import train_policy

    kw = _train(s, cfg)
    run = train_policy(
        _with_gripper_levels(s, cfg),
        s.out / "train-demos",
        s.out / "train" / "policy",
        teacher_path=s.out / "train" / "teacher" / "teacher.safetensors",
        imagine_path=s.out / "train" / "imagine" / "imagine.safetensors",
        steps=s.scale.policy_steps,
        scene_steps=s.scale.scene_steps,
        **kw,
    )
    return {"before": run.before, "after": run.after, "samples_per_s": run.samples_per_s}


def _with_gripper_levels(s: DemoSettings, cfg: LifdConfig) -> LifdConfig:
    """``cfg`` with the training demos' gripper commands as ``policy.gripper_levels``."""
    from lifd.do.actions import with_store_gripper_levels

    return with_store_gripper_levels(cfg, s.out / "train-demos")


def phase_model(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Assemble the stages' weights into one model folder ``out/model``."""
    from safetensors.torch import load_file

    from lifd.model import LifdModel
    from lifd.train.parts import load_module

    cfg = _with_gripper_levels(s, cfg)
    levels = cfg.policy.gripper_levels
    root = s.out / "train"
    model = LifdModel(cfg)
    load_module(model.encoder, root / "look" / "encoder.safetensors", "encoder")
    load_module(model.teacher, root / "teacher" / "teacher.safetensors", "teacher")
    load_module(model.imagine, root / "imagine" / "imagine.safetensors", "Imagine")
    parts = load_file(root / "policy" / "policy.safetensors")
    for prefix, module in (("readout.", model.readout), ("head.", model.head)):
        module.load_state_dict(
            {k[len(prefix) :]: v for k, v in parts.items() if k.startswith(prefix)}
        )
    model.set_normalization(
        action_mean=parts["action_mean"],
        action_std=parts["action_std"],
        proprio_mean=parts["proprio_mean"],
        proprio_std=parts["proprio_std"],
    )
    path = model.save(s.out / "model")
    return {
        "path": str(path),
        "parameters": sum(p.numel() for p in model.parameters()),
        "gripper_levels": list(levels),
    }


def phase_eval(s: DemoSettings, cfg: LifdConfig) -> dict[str, Any]:
    """Closed-loop rollouts with matched seeds: the policy, the expert, the two baselines."""
    from lifd.eval.envs import EnvSpec
    from lifd.eval.policies import PolicySpec
    from lifd.eval.report import summarize
    from lifd.eval.rollout import Perturbation
    from lifd.eval.runner import evaluate
    from lifd.policy.checkpoint import CheckpointTeacher

    del cfg
    size = s.config.encoder.image_size
    spec = EnvSpec(
        suite=s.suite,
        resolution=(size, size),
        view_resolution=(size, size),
        max_steps=s.scale.max_steps if s.suite == "ur5e" else None,
        scene=s.scene,
    )
    env = DemoEnv(spec, s.scale.max_steps)
    model = str(s.out / "model")
    lifd = DemoPolicy(model, s.scale.scene_steps, s.language)
    common: dict[str, Any] = {
        "env": env,
        "seeds": s.scale.seeds,
        "rollouts": s.scale.rollouts,
        "teacher": CheckpointTeacher(model),
        "workers": s.workers,
        "progress": s.progress,
    }
    methods: dict[str, Any] = {
        "lifd": lifd,
        "expert": PolicySpec("expert"),
        "hold": PolicySpec("hold"),
        "random": PolicySpec("random"),
    }
    clean = evaluate(methods, s.tasks, **common)
    occluded = evaluate(
        {"lifd": lifd},
        s.tasks,
        perturbations=(Perturbation(occlusion=s.scale.occlusion),),
        **common,
    )
    summary = summarize([*clean, *occluded], suite=s.suite, seeds=s.scale.seeds)
    (s.out / "eval").mkdir(parents=True, exist_ok=True)
    (s.out / "eval" / "rollouts.json").write_text(
        json.dumps(summary, indent=1, allow_nan=False) + "\n"
    )
    return {
        "groups": [{k: g[k] for k in ("method", "label", "average")} for g in summary["groups"]]
    }


def _group(groups: list[dict[str, Any]], method: str, label: str = "none") -> dict[str, Any]:
    for g in groups:
        if g["method"] == method and g["label"] == label:
            return g
    raise ConfigError(f"no evaluation group {method!r} / {label!r}")


def _cm(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    return f"{stat['mean']:.1f}" + ("" if se is None else f" ± {se:.1f}")


def _pct(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    se = stat.get("se")
    tail = "" if se is None else f" ± {100 * se:.1f}"
    return f"{100 * stat['mean']:.1f}{tail}"


def _num(value: object, digits: int = 3) -> str:
    if isinstance(value, Mapping):
        value = value.get("mean")
    return "-" if value is None else f"{float(value):.{digits}f}"  # type: ignore[arg-type]


def phase_report(s: DemoSettings, phases: _Phases, wall: float) -> dict[str, Any]:
    """Write ``report.md``, ``report.json`` and ``plots/`` from the phases' results."""
    from lifd.eval.plots import bar_plot, stepwise_plot
    from lifd.eval.report import markdown_table

    res = {k: v["result"] for k, v in phases.done.items()}
    groups = res["eval"]["groups"]
    rows = json.loads((s.out / "eval" / "rollouts.json").read_text())
    occ_label = f"occlusion {s.scale.occlusion:.0%}"
    arms = [("lifd", "none"), ("lifd", occ_label), ("expert", "none"), ("hold", "none")]
    arms.append(("random", "none"))
    table = []
    for method, label in arms:
        avg = _group(groups, method, label)["average"]
        near = avg.get("closest_approach_cm")
        table.append([method, label, _pct(avg["success"]), _num(avg["sci"]), _cm(near)])
    policy = _group(groups, "lifd")["average"]["success"]["mean"]
    baseline = max(_group(groups, m)["average"]["success"]["mean"] for m in ("hold", "random"))
    verdict = {"policy_success": policy, "best_trivial_baseline": baseline}
    verdict["well_above_baselines"] = bool(policy >= baseline + 0.3)

    plots = s.out / "plots"
    bar_plot(
        plots / "success.png",
        [f"{m}\n{lab}" for m, lab in arms],
        {
            "success %": (
                [
                    100 * (_group(groups, m, lab)["average"]["success"]["mean"] or 0)
                    for m, lab in arms
                ],
                [
                    100 * (_group(groups, m, lab)["average"]["success"]["se"] or 0)
                    for m, lab in arms
                ],
            )
        },
        ylabel="success %",
        title=f"{s.suite} {','.join(s.tasks)}: closed-loop success",
    )
    curves: dict[str, Any] = {}
    for label in ("none", occ_label):
        steps = [
            r["stepwise_sci"]
            for r in rows["rollouts"]
            if r["method"] == "lifd" and r["stepwise_sci"] and _label(r["perturbation"]) == label
        ]
        if steps:
            horizon = min(len(c) for c in steps)
            curves[f"lifd, {label}"] = np.mean([c[:horizon] for c in steps], axis=0)
    if curves:
        stepwise_plot(plots / "sci.png", curves, title="stepwise SCI_t against the teacher")

    timing = phases.seconds()
    report = {
        "scale": asdict(s.scale),
        "suite": s.suite,
        "tasks": list(s.tasks),
        "seed": s.seed,
        "preset": s.config.name,
        "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "seconds": {**timing, "total": max(wall, sum(timing.values()))},
        "results": res,
        "verdict": verdict,
    }
    (s.out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    lines = _markdown(s, report, table, markdown_table)
    (s.out / "report.md").write_text("\n".join(lines) + "\n")
    return {**verdict, "table": table}


_SCENE_NOTE = {"plain": ": fixed lighting, no distractors"}


def _label(pert: Mapping[str, Any]) -> str:
    occ = float(pert.get("occlusion") or 0.0)
    return f"occlusion {occ:.0%}" if occ > 0 else "none"


def _markdown(
    s: DemoSettings, report: dict[str, Any], table: list[list[str]], md: Callable[..., str]
) -> list[str]:
    sc = s.scale
    res = report["results"]
    v = report["verdict"]
    data = res["data"]
    lines = [
        f"# lifd demo ({sc.name} scale, {s.suite}: {', '.join(s.tasks)})",
        "",
        f"Scale: {data['episodes']} expert demos ({data['steps']} steps, mean length "
        f"{data['mean_length']:.1f}; scene `{s.scene}`{_SCENE_NOTE.get(s.scene, '')}"
        f"{_noise_note(s)}); "
        f"training steps look {sc.look_steps} (x{sc.look_batch} "
        f"scenes), teacher {sc.teacher_steps}, Imagine {sc.imagine_steps}, policy "
        f"{sc.policy_steps} (batch {sc.batch_size}, window {sc.window}); evaluation "
        f"{sc.seeds} seeds x {sc.rollouts} rollouts per task and method (matched episodes), "
        f"at most {sc.max_steps} steps, J = {sc.scene_steps}. Preset `{s.config.name}`, "
        f"{report['machine']['cpus']} CPUs, load average at the end "
        f"{report['machine']['load_average'][0]:.1f}.",
        "",
        "## Closed-loop success",
        "",
        md(["method", "perturbation", "success %", "SCI", "closest approach [cm]"], table),
        "",
        f"Policy {100 * v['policy_success']:.0f}% vs best trivial baseline "
        f"{100 * v['best_trivial_baseline']:.0f}%: "
        + ("well above." if v["well_above_baselines"] else "NOT well above (see notes)."),
        "",
        "## Training (held-out numbers before -> after)",
        "",
        md(
            ["stage", "metric", "before", "after"],
            [
                [
                    "look",
                    "loss",
                    _num(res["look"]["before"]["loss"]),
                    _num(res["look"]["after"]["loss"]),
                ],
                [
                    "imagine",
                    "SCI",
                    _num(res["imagine"]["before"].get("sci")),
                    _num(res["imagine"]["after"].get("sci")),
                ],
                [
                    "policy",
                    "L1",
                    _num(res["policy"]["before"]["l1"]),
                    _num(res["policy"]["after"]["l1"]),
                ],
            ],
        ),
        "",
        "## Wall time [s]",
        "",
        md(["phase", "seconds"], [[k, f"{t:.0f}"] for k, t in report["seconds"].items()]),
        "",
        "Closest approach: the least distance between the gripper's tool point and a task "
        "object over an episode, mean ± SE (it shows progress a failing policy still makes).",
        "",
        "Plots: `plots/success.png`, `plots/sci.png`. Rollouts: `eval/rollouts.json`.",
    ]
    if s.coding == "tcp_relative":
        lines += [
            "",
            "The policy predicts the TCP position relative to the current one (added back when "
            "acting) and sees the rotation vector in one hemisphere; see `lifd.do.actions`.",
        ]
    return lines


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` wrote.

    Attributes:
        report: ``report.md``.
        table: rows ``[method, perturbation, success %, SCI]`` of the closed-loop results.
        verdict: ``policy_success`` and ``best_trivial_baseline`` (fractions) and
            ``well_above_baselines`` (at least 30 points above).
    """

    report: Path
    table: list[list[str]]
    verdict: dict[str, Any]


def run_demo(s: DemoSettings, echo: Callable[[str], None] = lambda _: None) -> DemoResult:
    """Run (or finish) every phase of the demo into ``s.out``.

    Args:
        s: the settings.
        echo: receives one line per phase as it starts (the CLI prints them).

    Returns:
        The :class:`DemoResult`.

    Raises:
        ConfigError: bad settings, or an expert that failed demos.
    """
    start = time.perf_counter()
    s.out.mkdir(parents=True, exist_ok=True)
    cfg = _config(s)
    phases = _Phases(s.out, echo)
    (s.out / "settings.json").write_text(
        json.dumps(
            {"scale": asdict(s.scale), "suite": s.suite, "seed": s.seed, "config": to_dict(cfg)},
            indent=1,
        )
    )
    phases.run("data", lambda: phase_data(s))
    phases.run("prepare", lambda: phase_prepare(s, cfg))
    stages: tuple[tuple[str, Callable[[DemoSettings, LifdConfig], dict[str, Any]]], ...] = (
        ("look", phase_look),
        ("teacher", phase_teacher),
        ("imagine", phase_imagine),
        ("policy", phase_policy),
        ("model", phase_model),
        ("eval", phase_eval),
    )
    for name, fn in stages:
        phases.run(name, functools.partial(fn, s, cfg))
    verdict = phase_report(s, phases, time.perf_counter() - start)
    table = verdict.pop("table")
    return DemoResult(s.out / "report.md", table, verdict)


def with_scale(s: DemoSettings, **changes: Any) -> DemoSettings:  # noqa: ANN401
    """``s`` with fields of its scale replaced (for experiments and tests)."""
    return replace(s, scale=replace(s.scale, **changes))

"""CPU-scale replication on PickCube-v1: FM alone vs the paper's planner (FlowMPC), paired on the same seeds.

The demo pipeline (``lerobot_flowmpc.demo``) with a longer online phase (8000 env steps instead of 1500) that
collects with the paper's planner (``--policy.mode=flowmpc`` plus ``PLANNER_FLAGS``) and a success curve
against online env steps (20 episodes on seeds 300000+ every 1000 steps, FM's level as a line), then
evaluated on 400 held-out seeds (100000+; ``--eval_seed`` moves them, to measure again on new ones):
FM, FlowMPC, FlowMPC in ``rerank`` mode (``--rerank_rule``: with the camera, Q_min(x, a_0) among the 4 most
typical of the FM's 24 chunks, beside the medoid alone as its attribution row; with the state, the best of
the 24 by J), and the ablations (first ``ablation_episodes`` of the same seeds):
no FM proposals (``mppi``), no online data (the offline checkpoint), no constraint (trust region and gate
off). ``results.md`` has the paired sign tests against FM; ``curve.png`` the online curve. ``--control=true``
adds, on the same seeds, the FM through the planner (``--policy.trust_radius=0``: the FM's own chunks, the
planner's random draws) and pairs every policy with it too: FlowMPC's difference to that row is the
planner's own, without the FM's sampling noise.

``--expert=sac`` is the paper's data path: demonstrations from a SAC agent on the privileged state
(``--expert_path``, or trained first with the demo's ``SAC_RECIPE``, 150k env steps) instead of the scripted
expert, then the same FM, world model, online phase and evaluation.

    python benchmarks/bench_fm_vs_flowmpc.py --output_dir=outputs/bench_fm_vs_flowmpc
    python benchmarks/bench_fm_vs_flowmpc.py --output_dir=outputs/bench_rerank --flowmpc_mode=rerank
    python benchmarks/bench_fm_vs_flowmpc.py --output_dir=outputs/bench_sac --expert=sac --ablations=false
    python benchmarks/bench_fm_vs_flowmpc.py --output_dir=outputs/bench_rgb --obs_mode=rgb \
        --size.type=bench_rgb --ablations=false

``--obs_mode=rgb --size.type=bench_rgb`` is the paper's observation setting (camera + proprioception, no
object pose; FlowMPC's model state x = [s, z_viz] with the frozen FM's visual latent): ManiSkill's 128x128
camera stored as PNG, 200 demos, FM 64 x 8000 without random crop, its encoder resizing to 64x64 and
flattening the feature map, 8000 online env steps (no success curve unless ``--size.online_eval_freq=2000``),
200 evaluation episodes per policy. The evaluation stage splits each policy's seeds into one range per core,
one ``flowmpc-eval`` process each (``--eval_jobs``), shared by the FM and the planner (no overrides).

``--reward_mode=normalized_dense`` has the world model learn ManiSkill's shaped reward in [0, 1] (reach,
grasp, place; 1 at success) instead of the paper's binary success, in the demonstrations and the online
phase; the evaluation still measures success.

Options as the demo's (``DemoConfig``), with this benchmark's defaults: ``--size.type=bench``,
``--ablations=true``, ``--quiet=true``.
"""

from dataclasses import dataclass, field

from lerobot_flowmpc.cli_config import parse_cli
from lerobot_flowmpc.compat import reports_errors
from lerobot_flowmpc.demo.cli import run_config
from lerobot_flowmpc.demo.config import BenchSize, DemoConfig, DemoSize


@dataclass
class BenchConfig(DemoConfig):
    """The demo's options with the benchmark's defaults (``--help`` lists them)."""

    # Stage sizes: the bench preset (8000 online env steps, 400 episodes each); --size.<field> changes one.
    size: DemoSize = field(default_factory=BenchSize)
    # Also evaluate the ablations (mppi, no online data, no constraint) on the first ablation_episodes seeds.
    ablations: bool = True
    # Do not echo the training commands' output (logs/ keeps it).
    quiet: bool = True

    @reports_errors
    def __post_init__(self) -> None:
        super().__post_init__()
        if self.output_dir is None:
            raise ValueError("the benchmark needs a new folder for its outputs: pass --output_dir=<folder>")
        if self.size.eval_episodes < 200:
            raise ValueError(f"size.eval_episodes={self.size.eval_episodes}: the benchmark needs >= 200 "
                             "episodes per policy; fix --size.eval_episodes")


if __name__ == "__main__":
    run_config(parse_cli(BenchConfig))

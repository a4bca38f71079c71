"""BenchMARL's MASAC on Simple Spread, at this project's settings where BenchMARL lets them be set.

    python peers/benchmarl_spread.py --seed 0 --out results/spread_peer/benchmarl   # in the peer's venv

Runs in its own virtual environment (peers/README.md): BenchMARL pins torchrl < 0.12 and PettingZoo's
own MPE, which this project does not use. It imports nothing from the project.

Set to match run.py's MASAC: simple_spread_v3 with N 3, max_cycles 25, local_ratio 0.5; 256x256 ReLU
networks for actor and critics; Adam lr 1e-3; batch 128; gamma 0.99; Polyak tau 0.005; one optimizer
step per collected frame; a deterministic policy (the mean) in evaluation. BenchMARL's own defaults
stay, and are where the two learners differ: one actor's parameters shared by the agents; one critic
shared too (share_param_critic); gradients clipped to norm 5; alpha from a softplus-mapped
parameter towards its "auto" target entropy; Adam eps 1e-6; frames collected in blocks of 1000, then
1000 optimizer steps; a 1e6-row buffer; no warm-up block.

Writes OUT/seed<k>/: config.json (the settings above), evaluations.csv (frames, mean return per agent
over the evaluation episodes, their std and count) and timing.csv; BenchMARL's own folder (models,
logs) goes to OUT/seed<k>/benchmarl/, which is not kept with the results.
"""

import argparse
import csv
import json
import os
import sys
import time


def settings(a):
    """Every BenchMARL setting this script changes from BenchMARL's defaults."""
    return dict(task=dict(task="simple_spread_v3", N=3, max_cycles=25, local_ratio=0.5),
                experiment=dict(lr=1e-3, gamma=0.99, polyak_tau=0.005, off_policy_train_batch_size=128,
                                off_policy_collected_frames_per_batch=a.block, off_policy_n_optimizer_steps=a.block,
                                off_policy_n_envs_per_worker=1, max_n_frames=a.frames,
                                evaluation_interval=a.eval_every, evaluation_episodes=a.eval_episodes,
                                evaluation_deterministic_actions=True, loggers=["csv"], create_json=True,
                                render=False, checkpoint_interval=0, checkpoint_at_end=False),
                model=dict(num_cells=[256, 256], activation="ReLU"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--frames", type=int, default=100_000, help="environment steps (default: 100000)")
    p.add_argument("--eval-every", type=int, default=5000, help="frames between evaluations (default: 5000)")
    p.add_argument("--eval-episodes", type=int, default=100, help="episodes an evaluation (default: 100)")
    p.add_argument("--block", type=int, default=1000, help="frames a collection, and optimizer steps after it")
    p.add_argument("--out", required=True, help="the folder for seed<k>/")
    a = p.parse_args(argv)
    if a.eval_every % a.block:
        p.error(f"--eval-every {a.eval_every} must be a multiple of --block {a.block} (BenchMARL evaluates "
                "between blocks)")
    folder = os.path.join(a.out, f"seed{a.seed}")
    if os.path.exists(os.path.join(folder, "evaluations.csv")):
        p.error(f"{folder}/evaluations.csv exists already (it may be a committed result): give another --out")

    import torch
    from benchmarl.algorithms import MasacConfig
    from benchmarl.environments import PettingZooTask
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    torch.set_num_threads(1)
    s = settings(a)
    task = PettingZooTask.SIMPLE_SPREAD.get_from_yaml()
    task.config.update({k: v for k, v in s["task"].items() if k != "task"})
    config = ExperimentConfig.get_from_yaml()
    for k, v in s["experiment"].items():
        setattr(config, k, v)
    os.makedirs(os.path.join(folder, "benchmarl"), exist_ok=True)
    config.save_folder = os.path.join(folder, "benchmarl")
    model = MlpConfig(num_cells=[256, 256], activation_class=torch.nn.ReLU, layer_class=torch.nn.Linear)
    experiment = Experiment(task=task, algorithm_config=MasacConfig.get_from_yaml(), model_config=model,
                            critic_model_config=model, seed=a.seed, config=config)
    with open(os.path.join(folder, "config.json"), "w") as f:
        json.dump(dict(seed=a.seed, peer="BenchMARL MASAC", settings=s, command=" ".join(["python", *sys.argv])),
                  f, indent=1)
    start = time.perf_counter()
    experiment.run()
    seconds = time.perf_counter() - start
    write_evaluations(experiment.folder_name, folder)
    with open(os.path.join(folder, "timing.csv"), "w") as f:
        f.write(f"frames,seconds,frames_per_s\n{a.frames},{seconds:.1f},{a.frames / seconds:.2f}\n")
    print(f"BenchMARL MASAC, seed {a.seed}: {a.frames} frames in {seconds:.0f} s; {folder}/evaluations.csv")


def write_evaluations(benchmarl_folder, folder):
    """BenchMARL's JSON of evaluation returns (per episode, the return summed over steps of the mean
    reward over agents) -> evaluations.csv, one row per evaluation."""
    path = next(os.path.join(root, n) for root, _, names in os.walk(benchmarl_folder) for n in names
                if n.endswith(".json"))
    with open(path) as f:
        data = json.load(f)
    for _ in range(4):  # environment -> task -> algorithm -> seed -> its evaluations
        (data,) = data.values()
    steps = data
    rows = []
    for key, step in sorted(((k, v) for k, v in steps.items() if k.startswith("step_")),
                            key=lambda kv: kv[1]["step_count"]):
        returns = step["return"]
        mean = sum(returns) / len(returns)
        std = (sum((r - mean) ** 2 for r in returns) / max(1, len(returns) - 1)) ** 0.5
        rows.append([step["step_count"], f"{mean:.6g}", f"{std:.6g}", len(returns)])
    with open(os.path.join(folder, "evaluations.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frames", "eval_return_mean", "eval_return_std", "episodes"])
        w.writerows(rows)


if __name__ == "__main__":
    main()

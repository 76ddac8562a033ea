"""One training process of a data-parallel test (tests/models/test_distributed.py), started
with torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT).

    python ddp_worker.py grads DATA OUT.pt CONFIG_JSON   one ELBO step; this rank's gradients to OUT{rank}.pt
    python ddp_worker.py fit DATA CKPT CONFIG_JSON STEPS [resume]   ``fit`` (rank 0 writes CKPT)
"""

import json
import os
import sys

import numpy as np
import torch

from lssm_cli.models.distributed import World, process_group
from lssm_cli.models.train import ELBOUpdate, FitConfig, build_model, fit
from lssm_cli.data.sequences import Sequences

torch.set_num_threads(1)


def gradients(data_path: str, out: str, config: FitConfig) -> None:
    """The gradients one ``ELBOUpdate`` step leaves (averaged over the world, clipped)."""
    world = World.from_env()
    params, train = config.resolve()
    data = Sequences.from_datasets([data_path])
    torch.manual_seed(0)
    model = build_model(config, data.obs_dim, data.act_dim, data.goal_dim)
    with process_group(world, torch.device("cpu")):
        update = ELBOUpdate(model, train, data, data, 0, np.random.default_rng(0), meta=None, world=world)
        update.step(0)
    torch.save({k: p.grad for k, p in model.named_parameters()}, out)


if __name__ == "__main__":
    mode, data_path, out, config = sys.argv[1], sys.argv[2], sys.argv[3], FitConfig(**json.loads(sys.argv[4]))
    if mode == "grads":
        gradients(data_path, out.replace(".pt", f"{World.from_env().rank}.pt"), config)
    else:
        fit([data_path], out, config, int(sys.argv[5]), resume=len(sys.argv) > 6)
    sys.exit(0 if os.environ.get("RANK") is not None else 1)

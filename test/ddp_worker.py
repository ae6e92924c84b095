"""A pose-stage worker for test_distributed.py, run by torchrun with 1 or 2 ranks.

It runs the Trainer's own step (under DistributedDataParallel with 2 ranks) on the first
global batches of the pose stage and saves, from every rank, the gradients the optimiser
sees before its first step and the weights after ``steps`` steps.

    python -m torch.distributed.run --standalone --nproc-per-node N ddp_worker.py SCENE OUT
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from tiny_scene import TINY

from structpose_ros.training import config as tc
from structpose_ros.training import distributed
from structpose_ros.training.dataset import GeometryDataset, TrainingData, collate, epoch_order
from structpose_ros.training.sources import FrameSource
from structpose_ros.training.trainer import Trainer, set_batchnorm_eval

STEPS = 3


def main(scene: str, out: str) -> None:
    # oneDNN picks its convolution kernels by batch size, so a batch of 2 and two batches of 1
    # round differently, and the SVD's backward amplifies that; the native kernels compute
    # each image alike whatever the batch, which leaves only the order of the gradient sums.
    torch.backends.mkldnn.enabled = False
    world = distributed.world_from_env()
    device = torch.device("cpu")
    distributed.init(world, device)
    # float32: bfloat16 autocast (auto's choice on a CPU with bf16 units) rounds a batch of 2
    # and two batches of 1 differently too.
    cfg = tc.profile("cpu").replace(**TINY, stage1_epochs=0, stage2_epochs=1,
                                    precision="float32")
    data = TrainingData(FrameSource(scene), cfg.input_size, progress=False, log=lambda m: None)
    trainer = Trainer(cfg, data, out, device, progress=False, log=lambda m: None, world=world)
    net = trainer.build_network()
    opt = trainer.optimizer(net, 2)
    grads: dict[str, torch.Tensor] = {}

    def keep_first_gradients(optimizer, args, kwargs):  # noqa: ARG001 - hook signature
        if not grads:
            grads.update({name: p.grad.detach().clone() for name, p in net.named_parameters()
                          if p.grad is not None})

    opt.register_step_pre_hook(keep_first_gradients)
    model = trainer.stage_model(net)
    net.train()
    set_batchnorm_eval(net)
    dataset = GeometryDataset(data, cfg, augment=True, stage=2)
    dataset.set_epoch(0)
    order = epoch_order(len(dataset), cfg.seed, 2, 0).tolist()
    bs = cfg.batch_size
    for k in range(STEPS):
        share = distributed.local_slice(world, order[k * bs:(k + 1) * bs])
        trainer.step(model, net, opt, 2, collate([dataset[i] for i in share]))
    torch.save({"grads": grads, "weights": {k: v.detach().clone()
                                            for k, v in net.state_dict().items()}},
               Path(out) / f"rank{world.rank}-of-{world.size}.pt")
    distributed.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

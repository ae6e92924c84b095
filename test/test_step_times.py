"""``structpose bench mapping --step-times``: every lever's step timed against the baseline."""

from structpose_ros.bench.step_times import CROP_PX, FREEZE, table, time_variants, variants


def test_every_variant_is_timed_interleaved_and_reported_against_the_baseline():
    found = variants(96, 80, 2, compile_step=False)
    names = [v.name for v in found]
    assert names == ["baseline", "channels-last", "torch.compile", *FREEZE,
                     f"crop {CROP_PX[0]}x{CROP_PX[1]}"]
    times = time_variants(found, rounds=2, steps=1, warmup=0)
    assert set(times) == set(names) - {"torch.compile"}
    assert all(len(t) == 2 and min(t) > 0 for t in times.values())
    text = table(found, times, batch_size=2).splitlines()
    assert text[1].startswith("baseline") and " 1.00x" in text[1]
    assert "torch.compile" in text[3] and "not available: RuntimeError: not asked for" in text[3]


def test_frozen_layers_get_no_gradient_and_the_rest_still_learns():
    import torch

    frozen = variants(96, 80, 2, compile_step=False)[3]
    assert frozen.name == "freeze stem+layer1" and frozen.step is not None
    before = {n: p.detach().clone() for n, p in frozen.net.named_parameters()}
    frozen.step()
    moved = {n for n, p in frozen.net.named_parameters() if not torch.equal(p, before[n])}
    assert not any(n.startswith(("stem.", "layer1.")) for n in moved)
    assert any(n.startswith("layer2.") for n in moved)


def test_variants_time_the_precision_training_takes():
    import torch

    found = variants(96, 80, 2, compile_step=False, precision="bfloat16")
    baseline = found[0]
    assert baseline.step is not None
    before = {n: p.detach().clone() for n, p in baseline.net.named_parameters()}
    baseline.step()      # autocast forward, float32 loss: the weights (float32) still learn
    assert all(p.dtype == torch.float32 for p in baseline.net.parameters())
    assert any(not torch.equal(p, before[n]) for n, p in baseline.net.named_parameters())

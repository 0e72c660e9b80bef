"""pwfs_trainer/model.py: the paper CNN's shape and parameter count, the pupil-mask layer, BatchNorm folding."""
import os

import numpy as np
import pytest
import torch

from pwfs_trainer import data, synth
from pwfs_trainer.export import fold_batchnorm
from pwfs_trainer.model import (ModelConfig, PWFSNet, PupilMask, count_parameters,
                           parameter_formula)

torch.set_num_threads(2)


def test_paper_parameter_count():
    # 3 blocks of 16 5x5: 16*(1*25+1) + 2*16*(16*25+1); projection 16*25+1; linear 11280*400.
    cfg = ModelConfig()
    convs = 16 * 26 + 2 * 16 * (16 * 25 + 1) + (16 * 25 + 1)
    assert convs == 13649
    assert parameter_formula(cfg) == convs + 11280 * 400 == 4525649
    assert count_parameters(PWFSNet(cfg)) == 4525649
    q = ModelConfig(in_channels=4, height=70, width=70, n_mask=2820, layout="quadrants")
    # First conv 4 -> 16: 16*(4*25+1) = 1616; the linear is a quarter of the full frame's.
    assert count_parameters(PWFSNet(q)) == parameter_formula(q) == 1616 + 2 * 6416 + 401 + 2820 * 400 == 1142849
    for c in (ModelConfig(channels=8, depth=5, kernel=3, n_mask=100, n_modes=7, batchnorm=True),
              ModelConfig(depth=1, kernel=7, n_mask=50, n_modes=3)):
        assert count_parameters(PWFSNet(c)) == parameter_formula(c)


def test_paper_config_on_full_size_calibration(tmp_path):
    # The paper geometry (140 px frame, 60 px pupils): the mask is the union of the 4 pupils.
    calib = data.open_calibration(synth.write_calibration(str(tmp_path), 140, 60, 35, n_modes=1))
    mask = data.mask_indices(calib.valid_pixels, (140, 140), "full")
    assert len(mask) == calib.valid_pixels.size
    cfg = ModelConfig(n_mask=len(mask))
    net = PWFSNet(cfg, mask)
    assert count_parameters(net) == 13649 + 400 * len(mask)
    with torch.no_grad():
        assert net(torch.zeros(2, 1, 140, 140)).shape == (2, 400)


def test_mask_gathers_exactly_the_indices():
    idx = [24, 0, 7, 3, 12]
    m = PupilMask(idx, 25)
    x = torch.randn(3, 1, 5, 5)
    out = m(x)
    assert out.shape == (3, 5)
    for j, i in enumerate(idx):
        torch.testing.assert_close(out[:, j], x[:, 0, i // 5, i % 5], rtol=0, atol=0)
    with pytest.raises(ValueError):
        PupilMask([25], 25)
    # In the network the mask reads the projection's output: a gradient reaches only those pixels.
    net = PWFSNet(ModelConfig(height=5, width=5, channels=2, depth=1, kernel=3, n_mask=5, n_modes=2), idx)
    feat = torch.randn(1, 1, 5, 5, requires_grad=True)
    net.fc(net.mask(feat)).sum().backward()
    assert set(np.flatnonzero(feat.grad.numpy().ravel())) <= set(idx)


def test_fold_batchnorm_matches_eval_mode():
    torch.manual_seed(0)
    conv, bn = torch.nn.Conv2d(3, 4, 5, padding=2, bias=False), torch.nn.BatchNorm2d(4)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 2)
        bn.bias.uniform_(-1, 1)
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.1, 3)
    bn.eval()
    x = torch.randn(2, 3, 9, 9)
    w, b = fold_batchnorm(conv, bn)
    y = torch.nn.functional.conv2d(x, torch.from_numpy(w), torch.from_numpy(b), padding=2)
    torch.testing.assert_close(y, bn(conv(x)), rtol=1e-5, atol=1e-5)

"""TRN head and the LSTM heads: shapes, the intention-initialised decoder, every part used."""
from __future__ import annotations

import torch

from stages.driver_model.trn import LSTMHead, TRNHead


def test_trn_shapes_and_all_parts_get_gradient():
    torch.manual_seed(0)
    head = TRNHead(d=16, intention_dim=12, hidden=32, dec_steps=3, num_classes=2, dropout=0.0)
    x, intent = torch.randn(4, 20, 16), torch.randn(4, 12)
    logits, future = head(x, intent)
    assert logits.shape == (4, 2) and future.shape == (4, 20, 3, 2)
    (logits.square().sum() + future.square().sum()).backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_trn_reads_intention_history_and_current_frame():
    torch.manual_seed(1)
    head = TRNHead(d=8, intention_dim=6, hidden=16, dec_steps=3, dropout=0.0).eval()
    x, intent = torch.randn(2, 10, 8), torch.randn(2, 6)
    base, _ = head(x, intent)
    assert not torch.allclose(base, head(x, intent + 1.0)[0])            # decoder h0 <- intention
    early = x.clone()
    early[:, 0] += 1.0
    assert not torch.allclose(base, head(early, intent)[0])              # history
    # the STA sees x_T directly: with the encoder's input weights for x zeroed, x_T
    # still moves the logits (through the current-feature slot of the concat)
    with torch.no_grad():
        head.enc_cell.weight_ih[:, :8] = 0
    base, _ = head(x, intent)
    late = x.clone()
    late[:, -1] += 1.0
    assert not torch.allclose(base, head(late, intent)[0])
    # decoder length changes the anticipated steps
    assert TRNHead(8, 6, 16, 1)(x, intent)[1].shape == (2, 10, 1, 2)


def test_lstm_heads():
    torch.manual_seed(2)
    x, intent = torch.randn(3, 20, 8), torch.randn(3, 5)
    plain = LSTMHead(8, 16, 2, dropout=0.0).eval()
    assert plain(x).shape == (3, 2)
    assert torch.equal(plain(x, intent), plain(x, intent * 5))            # no intention input
    multi = LSTMHead(8, 16, 2, intention_dim=5, dropout=0.0).eval()
    assert multi(x, intent).shape == (3, 2)
    assert not torch.allclose(multi(x, intent), multi(x, intent * 5))

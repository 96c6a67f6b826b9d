"""Projection heads over the per-step ego features (paper §4.3).

`TRNHead` follows the Temporal Recurrent Network of Xu et al. (ICCV 2019) as its public
code runs it, with the DROID change to the decoder's initial hidden state:

    for t = 1..T:
        enc_h, enc_c = EncLSTM([x_t, future_{t-1}], (enc_h, enc_c))   # STA input
        dec_h = fc_relu(intention)          # DROID: intention-aware (TRN: fc_relu(enc_h))
        dec_c = fc_relu(enc_c)              # TRN's cell transfer keeps the history
        u = 0, future_t = 0
        repeat dec_steps:                   # decoder forecasts t+1 .. t+dec_steps
            dec_h, dec_c = DecLSTM(u, (dec_h, dec_c))
            s = dec_classifier(dec_h)        # anticipated Go/Stop
            u = fc_relu(s)                   # next decoder input from its own prediction
            future_t += fc_relu(dec_h)       # future gate: embedded states summed
        future_t /= dec_steps               # TRN averages the sum (a fixed scale)
    Go/Stop = Linear(dropout([enc_h_T (historical), x_T (current), future_T (future)]))

The STA concatenation is TRN's: the encoder reads [current, future] at each step and its
hidden state is the accumulated history; the final classifier reads all three.
The decoder scores of every step are returned (`future_logits`, (B, T, dec_steps, C)):
as in TRN, training supervises the forecast of step t, j with the label of frame t + j
(stages/training/loop.py, `future_loss_weight`).

`LSTMHead` is the encoder LSTM alone (I3D+LSTM, GCN) and, with `intention_dim`, the
multi-head baseline (response from [interaction, intention]).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn


def fc_relu(i: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, o), nn.ReLU())


class TRNHead(nn.Module):
    """x (B, T, D) ego features, intention (B, I) -> (logits (B, C), future_logits (B, T, dec, C))."""

    def __init__(self, d: int, intention_dim: int, hidden: int, dec_steps: int,
                 num_classes: int = 2, dropout: float = 0.1) -> None:
        super().__init__()
        self.hidden, self.dec_steps, self.d = hidden, dec_steps, d
        self.enc_cell = nn.LSTMCell(2 * d, hidden)
        self.dec_cell = nn.LSTMCell(hidden, hidden)
        self.h_from_intention = fc_relu(intention_dim, hidden)
        self.c_trans = fc_relu(hidden, hidden)
        self.fusion_linear = fc_relu(num_classes, hidden)
        self.future_linear = fc_relu(hidden, d)
        self.dec_classifier = nn.Linear(hidden, num_classes)
        self.sta_classifier = nn.Linear(hidden + 2 * d, num_classes)
        self.drop = nn.Dropout(dropout)

    def _decode(self, h0: torch.Tensor, enc_c: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        dec_h, dec_c = h0, self.c_trans(enc_c)
        u = h0.new_zeros(h0.shape[0], self.hidden)
        future = h0.new_zeros(h0.shape[0], self.d)
        scores = []
        for _ in range(self.dec_steps):
            dec_h, dec_c = self.dec_cell(self.drop(u), (dec_h, dec_c))
            s = self.dec_classifier(self.drop(dec_h))
            scores.append(s)
            u = self.fusion_linear(s)
            future = future + self.future_linear(dec_h)
        return future / self.dec_steps, scores

    def forward(self, x: torch.Tensor, intention: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, t, _ = x.shape
        enc_h = x.new_zeros(b, self.hidden)
        enc_c = x.new_zeros(b, self.hidden)
        future = x.new_zeros(b, self.d)
        h0 = self.h_from_intention(intention)                                # (B, H)
        per_step: list[torch.Tensor] = []
        for step in range(t):
            enc_h, enc_c = self.enc_cell(self.drop(torch.cat([x[:, step], future], 1)), (enc_h, enc_c))
            future, scores = self._decode(h0, enc_c)
            per_step.append(torch.stack(scores, dim=1))                      # (B, dec, C)
        sta = torch.cat([enc_h, x[:, -1], future], dim=1)                    # (B, H + 2D)
        return self.sta_classifier(self.drop(sta)), torch.stack(per_step, dim=1)


class LSTMHead(nn.Module):
    """x (B, T, D) -> logits (B, C); with intention_dim, logits from [h_T, intention]."""

    def __init__(self, d: int, hidden: int, num_classes: int = 2, intention_dim: Optional[int] = None,
                 dropout: float = 0.1, layers: int = 1) -> None:
        super().__init__()
        self.lstm = nn.LSTM(d, hidden, num_layers=layers, batch_first=True)
        self.intention_dim = intention_dim
        self.classifier = nn.Linear(hidden + (intention_dim or 0), num_classes)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, intention: Optional[torch.Tensor] = None) -> torch.Tensor:
        _, (h, _) = self.lstm(self.drop(x))
        z = h[-1]                                                            # (B, hidden)
        if self.intention_dim:
            z = torch.cat([z, intention], dim=1)
        return self.classifier(self.drop(z))

"""The paper's published numbers (Seferian & Yang, "Enhancing autonomous vehicle safety in rain"), once.

Every report that puts the paper beside our results reads them from here, so a typo can only be made
(and fixed) in one place. Values are exactly as printed in the paper.
"""

from __future__ import annotations

#: Table 1, "MSE loss comparison of different batching schemes" (train, validation, test loss).
TABLE1_MSE: dict[str, dict[str, float]] = {
    "stsb": {"train": 0.0122, "val": 0.0821, "test": 0.0132},
    "strb": {"train": 0.0012, "val": 0.0130, "test": 0.0106},
    "rtrb": {"train": 0.0014, "val": 0.0164, "test": 0.0115},
}

#: Table 2, "Mean absolute steering angle error" in steering-wheel degrees. The paper's "Derained" row
#: is derained heavy rain (Figure 13 and the text compare it with heavy rain); it reports no steering
#: error for derained light rain or for PReNet.
TABLE2_MAE_DEG: dict[str, float] = {
    "clear": 0.356,
    "heavy_rain": 1.204,
    "light_rain": 0.561,
    "derained_heavy": 0.508,
}

#: R² of the clear-frame predictions regressed on another condition's (Figures 15 and 16). For heavy
#: rain the paper gives no number, only "nearly no correlation".
REGRESSION_R2: dict[str, float] = {
    "derained_heavy": 0.956,
    "light_rain": 0.895,
}

#: How the paper trained and evaluated (sections 2-4).
SETUP: dict[str, object] = {
    "epochs": 100,
    "batch_size": 10,
    "lr": 2e-4,
    "betas": (0.5, 0.999),
    "loss": "mse",
    "width": 64,
    "train_pairs": 16_000,
    "val_pairs": 1_600,
    "test_pairs": 2_000,
    "data": "CARLA 0.9.14 with modified rain (train Town01/03/04/07/10, val Town02, test Town05)",
    "hardware": "AMD Ryzen 9 7950X, 32 GB RAM, NVIDIA GeForce RTX 4090",
}

#: The scheme order by test loss the paper found (best first).
TABLE1_RANKING = sorted(TABLE1_MSE, key=lambda s: TABLE1_MSE[s]["test"])

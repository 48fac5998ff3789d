"""The timeseries columns: their names and their one owner (README, "Outputs"; the signals are
defined in docs/method.md sections 3, 5.3 and 6.3).

One row per sample t_k plus a final row (qp_status 'end') with the state at the end.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

# signal -> its three columns; earth frame for poses and errors, body frame for velocities
COLUMNS = {
    "eta": ("x", "y", "psi"), "eta_bar": ("x_bar", "y_bar", "psi_bar"), "eta_com": ("x_com", "y_com", "psi_com"),
    "e": ("e_x", "e_y", "e_psi"), "e_bar": ("ebar_x", "ebar_y", "ebar_psi"),
    "nu": ("u", "v", "r"), "nu_bar": ("u_bar", "v_bar", "r_bar"),
    "omega": ("omega_u", "omega_v", "omega_r"), "omega_bar": ("omegabar_u", "omegabar_v", "omegabar_r"),
    "w": ("w_x", "w_y", "w_psi"),
}
SCALARS = ("z_ratio", "qp_status", "solve_time_us", "cost")
# signals only some controllers have: offset_free's disturbance estimate (earth frame); the dynamic model's
# forces, body frame (N, N, N m): commanded at the sample, delivered (its actuator model), the reference's, and
# its bias estimate (docs/method.md section 10)
OPTIONAL = {"d_hat": ("dhat_x", "dhat_y", "dhat_psi"), "tau_c": ("tauc_X", "tauc_Y", "tauc_N"),
            "tau_hat": ("tauhat_X", "tauhat_Y", "tauhat_N"), "tau_bar": ("taubar_X", "taubar_Y", "taubar_N"),
            "b_hat": ("bhat_X", "bhat_Y", "bhat_N")}


def columns(signal: str) -> list[str]:
    """The column names of one signal, e.g. columns('e') == ['e_x', 'e_y', 'e_psi']."""
    return list(COLUMNS[signal] if signal in COLUMNS else OPTIONAL[signal])


def timeseries(t: np.ndarray, signals: dict, scalars: dict, extra: dict | None = None) -> pd.DataFrame:
    """The timeseries table. signals: name -> (n, 3) arrays (keys of COLUMNS); scalars: the
    SCALARS -> (n,) arrays; extra: further columns (an FMU plant's logged outputs)."""
    data = {"t": t}
    for key, names in COLUMNS.items():
        for j, name in enumerate(names):
            data[name] = signals[key][:, j]
    data["w_norm"] = np.linalg.norm(signals["w"], axis=1)
    for key, names in OPTIONAL.items():
        if key in signals:
            data.update({name: signals[key][:, j] for j, name in enumerate(names)})
    data.update({k: scalars[k] for k in SCALARS})
    data.update(extra or {})
    return pd.DataFrame(data)

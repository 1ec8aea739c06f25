"""configs/unifloral/ against the paper's appendix table "Hyperparameters of prior algorithms in
Unifloral", held here as data: every fixed value of every config is the table's, a swept range
spans the table's range, and where a config departs from the table the departure is listed with
its reason. TD3-AWR and MoBRAC are the ReBRAC column plus what they add."""

import pytest
import yaml

from conftest import REPO

SWEPT = "swept"  # the table gives a range: the config must sweep it
R = lambda lo, hi: (SWEPT, lo, hi)  # noqa: E731
D256, D3x256 = [256, 256], [256, 256, 256]

# One row of the table per switch, in the config's names: (IQL, SAC-N, EDAC, TD3-BC, ReBRAC).
TABLE = {
    "batch_size": (256, 256, 256, 256, 1024),
    "actor_lr": (3e-4, 3e-4, 3e-4, 3e-4, 1e-3),
    "lr": (3e-4, 3e-4, 3e-4, 3e-4, 1e-3),
    "lr_schedule": ("cosine", "constant", "constant", "constant", "constant"),
    "gamma": (0.99,) * 5,
    "polyak_step": (0.005,) * 5,
    "normalize_obs": (True, False, False, True, False),
    "actor_hidden_dims": (D256, D3x256, D3x256, D256, D3x256),
    "actor_ln": (False, False, False, False, True),
    "deterministic": (False, False, False, True, True),
    "deterministic_eval": (True, False, False, False, False),
    "tanh_mean": (True, False, False, True, True),
    "log_std_param": (True, False, False, False, False),
    "log_std_min": (-20.0, -5.0, -5.0, -5.0, -5.0),
    "log_std_max": (2.0,) * 5,
    "num_critics": (2, R(5, 200), R(10, 50), 2, 2),
    "critic_hidden_dims": (D256, D3x256, D3x256, D256, D3x256),
    "critic_ln": (False, False, False, False, True),
    "actor_bc_coef": (1.0, 0.0, 0.0, 1.0, R(5e-4, 1.0)),
    "actor_q_coef": (0.0, 1.0, 1.0, R(1.0, 4.0), 1.0),
    "q_target_in_actor": (False,) * 5,
    "normalize_q": (False, False, False, True, True),
    "aggregate_q": ("min", "min", "min", "first", "min"),
    "use_awr": (True, False, False, False, False),
    "awr_temperature": (R(0.5, 10.0), 1.0, 1.0, 1.0, 1.0),
    "awr_exp_adv_clip": (100.0,) * 5,
    "critic_bc_coef": (0.0, 0.0, 0.0, 0.0, R(0.0, 0.1)),
    "critic_updates_per_step": (1, 1, 1, 2, 2),
    "diversity_coef": (0.0, 0.0, R(0.0, 1000.0), 0.0, 0.0),
    "policy_noise": (0.0, 0.0, 0.0, 0.2, 0.2),
    "noise_clip": (0.0, 0.0, 0.0, 0.5, 0.5),
    "target_actor": (False, False, False, True, True),
    "entropy_loss": (False, True, True, False, False),
    "actor_entropy_coef": (0.0, 1.0, 1.0, 0.0, 0.0),
    "critic_entropy_coef": (0.0, 1.0, 1.0, 0.0, 0.0),
    "value_target": (False,) * 5,
    "value_expectile": (R(0.5, 0.9), 0.8, 0.8, 0.8, 0.8),
    # Not rows of the table, but fixed in the released unified file, so the table's coefficients
    # mean what they meant there: the BC term summed over action dimensions, the released
    # initialisation (hidden biases 0.1, uniform output heads) for every method.
    "bc_mean_over_actions": (False,) * 5,
    "init": ("released",) * 5,
}
COLUMNS = ("iql", "sac_n", "edac", "td3_bc", "rebrac")
# What TD3-AWR and MoBRAC add to the ReBRAC column (the paper's section on the new methods).
ADDED = {
    "td3_awr": {"use_awr": True, "awr_temperature": R(0.5, 10.0), "value_expectile": R(0.5, 0.9)},
    "mobrac": {"model_based": True, "real_ratio": 0.05, "rollout_length": R(1, 5)},
}
ADDED["mobrac"] |= {"penalty_coef": R(0.0, 5.0), "penalty_type": "max_std"}
# Where a config departs from the table on purpose: (config, switch) -> the config's value, why.
DEPARTURES = {
    ("iql", "value_target"): (
        True,
        "IQL's critic regresses on r + gamma V(s') (its eq. 6); the released unified config's "
        "False regresses it on min Q'(s', pi(s')), which is not IQL (--value_target False "
        "restores it)",
    ),
}


def config(name: str) -> dict:
    return yaml.safe_load((REPO / "configs" / "unifloral" / f"{name}.yaml").read_text())[
        "parameters"
    ]


def expected(name: str) -> dict:
    column = COLUMNS.index("rebrac" if name in ADDED else name)
    rows = {switch: values[column] for switch, values in TABLE.items()}
    return {**rows, **ADDED.get(name, {})}


def assert_matches(name: str, switch: str, spec: dict, want):
    if isinstance(want, tuple) and want[0] == SWEPT:
        assert "values" in spec, f"{name}.{switch}: the table sweeps it; the config fixes it"
        assert (min(spec["values"]), max(spec["values"])) == want[1:], (name, switch, spec)
    else:
        assert spec == {"value": want}, f"{name}.{switch}: table {want!r}, config {spec!r}"


@pytest.mark.parametrize("name", COLUMNS + tuple(ADDED))
def test_every_fixed_value_and_range_is_the_papers_table(name):
    ours = config(name)
    for switch, want in expected(name).items():
        if (name, switch) in DEPARTURES:
            want = DEPARTURES[name, switch][0]
        assert_matches(name, switch, ours[switch], want)


def test_every_switch_of_unifloral_has_a_row_or_is_not_a_table_setting():
    """A switch added to unifloral.py needs a row here (or a reason it is not one of the
    table's)."""
    # value_critic: IQL's target critics (the released unified file reads the online ones, a
    # choice the table does not show: docs/settings.md)
    not_in_table = {"init_entropy_coef", "model_based", "num_updates", "eval_interval"}
    not_in_table |= {"value_critic"}
    not_in_table |= {"eval_final_episodes", "dataset", "seed"}
    model = {"rollout_interval", "rollout_batch_size", "rollout_length", "model_retain_epochs"}
    model |= {"real_ratio", "penalty_type", "penalty_coef"}
    for name in COLUMNS:
        assert set(config(name)) - not_in_table - model <= set(TABLE), name

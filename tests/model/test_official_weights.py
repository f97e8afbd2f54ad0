"""The official-format weight recipe reproduces the recorded draws: the parity vectors were made
with exactly these state dicts (``tests/data_files/parity/official_keys.json``)."""

import pytest

from official_weights import make_official_state_dict, official_keys, state_dict_checksum
from parity_data import CONFIGS, all_cases, load_case

RECORDED = official_keys()["state_dict_checksums"]


def test_every_config_has_recorded_checksums_and_the_parity_seeds_are_among_them():
    assert sorted(RECORDED) == sorted(CONFIGS)
    for config, case in all_cases():
        assert str(int(load_case(config, case)["weights_seed"])) in RECORDED[config], (config, case)


@pytest.mark.parametrize(("config", "seed"), [(c, s) for c in sorted(RECORDED) for s in sorted(RECORDED[c])])
def test_official_state_dict_checksum_matches_the_recorded_one(config, seed):
    state = make_official_state_dict(config, int(seed))
    assert state_dict_checksum(state) == RECORDED[config][seed]


def test_the_checksum_sees_a_one_bit_change_and_a_renamed_key():
    config = sorted(RECORDED)[0]
    seed = sorted(RECORDED[config])[0]
    state = make_official_state_dict(config, int(seed))
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel())
    changed = dict(state)
    changed[name] = state[name].clone()
    changed[name].view(-1)[0] = changed[name].view(-1)[0].nextafter(changed[name].view(-1)[0] + 1)
    assert state_dict_checksum(changed) != RECORDED[config][seed]
    renamed = {("x" + k if k == name else k): v for k, v in state.items()}
    assert state_dict_checksum(renamed) != RECORDED[config][seed]

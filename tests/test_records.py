"""RunRecord: JSON round trip into the same dataclass, atomic writes, config hashes."""

from __future__ import annotations

import json
import math

import pytest

from offshift.records import (
    CodeVersion,
    DatasetInfo,
    EvalPoint,
    RecordError,
    RunRecord,
    TrainEpisode,
    code_version,
    config_hash,
    load_records,
    package_versions,
)


def full_record(**changes) -> RunRecord:
    p1 = EvalPoint(step=10, mean_return=12.5, std_return=1.5, normalized_score=3.25, returns=(11.0, 14.0),
                   lengths=(5, 7))
    p2 = EvalPoint(step=20, mean_return=9.0, std_return=0.0, normalized_score=None, returns=(9.0, 9.0), lengths=(3, 3))
    fields = dict(
        run_key="abc",
        group_key="def",
        algorithm="cql",
        kind="offline",
        env_id="Hopper-v5",
        preset="small",
        algo_config={"actor_hidden": [64, 64], "gamma": 0.99, "lagrange": None},
        trainer_config={"steps": 20, "seed": 3},
        dataset=DatasetInfo(dataset_id="hopper-medium-10k", source="/x.hdf5", checksum="sha256:00", env_id="Hopper-v5",
                            transitions=10_000, episodes=40),
        shift=8.0,
        shifts=(0.0, 8.0),
        scale=1.0,
        terminal_mode="absorbing",
        gamma=0.99,
        shift_via="init",
        seed=3,
        policy_index=1,
        num_policies=2,
        members=2,
        references={"min_score": -20.272305, "max_score": 3234.3, "source": "D4RL"},
        eval_env="Hopper-v5",
        eval_seeds=(1, 2),
        curve=(p1, p2),
        final=p2,
        best=p1,
        train_episodes=(TrainEpisode(step=4, episode_return=-3.5, length=4),),
        status="completed",
        error=None,
        steps_done=20,
        env_steps=0,
        wall_time_s=1.25,
        updates_per_s=16.0,
        code=CodeVersion(version="0.1.0", commit="f" * 40, dirty=True),
        packages={"torch": "2.13.0", "mujoco": None},
        machine={"cpu_count": 2},
        command="offshift train --algo cql",
        created="2026-01-01T00:00:00+00:00",
        extra={"note": [1, 2]},
    )
    fields.update(changes)
    return RunRecord(**fields)


def test_round_trip_is_the_same_dataclass(tmp_path):
    rec = full_record()
    path = rec.save(tmp_path / "r.json")
    back = RunRecord.load(path)
    assert back == rec
    assert back.final_score is None and back.best_score == 3.25 and back.final_return == 9.0
    assert isinstance(back.curve[0], EvalPoint) and isinstance(back.dataset, DatasetInfo)
    assert json.loads(path.read_text())["shift"] == 8.0
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary left behind


def test_round_trip_minimal_and_nonfinite(tmp_path):
    nan_point = EvalPoint(step=1, mean_return=float("nan"), std_return=float("inf"), normalized_score=None,
                          returns=(float("nan"),), lengths=(1,))
    rec = RunRecord(run_key="k", group_key="g", algorithm="td3", kind="online", env_id="Pendulum-v1", shift=None,
                    curve=(nan_point,), status="failed", error="non-finite")
    text = (rec.save(tmp_path / "r.json")).read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    back = RunRecord.load(tmp_path / "r.json")
    assert math.isnan(back.curve[0].mean_return) and back.curve[0].std_return == math.inf
    assert back.shift is None and back.dataset is None and back.code is None


def test_numbers_exclude_times_only():
    a, b = full_record(), full_record(wall_time_s=99.0, updates_per_s=1.0, created="later", machine={})
    assert a.numbers() == b.numbers()
    assert a.numbers() != full_record(curve=()).numbers()


def test_bad_files_are_record_errors(tmp_path):
    with pytest.raises(RecordError, match="no such"):
        RunRecord.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(RecordError, match="bad.json"):
        RunRecord.load(tmp_path / "bad.json")
    d = full_record().to_dict()
    (tmp_path / "extra.json").write_text(json.dumps({**d, "surprise": 1}))
    with pytest.raises(RecordError, match="surprise"):
        RunRecord.load(tmp_path / "extra.json")
    (tmp_path / "schema.json").write_text(json.dumps({**d, "schema": 99}))
    with pytest.raises(RecordError, match="schema"):
        RunRecord.load(tmp_path / "schema.json")
    with pytest.raises(ValueError, match="status"):
        full_record(status="exploded")


def test_load_records_walks_folders(tmp_path):
    full_record(policy_index=0).save(tmp_path / "a" / "records" / "00.json")
    full_record(policy_index=1).save(tmp_path / "a" / "records" / "01.json")
    recs = load_records([tmp_path])
    assert [r.policy_index for r in recs] == [0, 1]


def test_config_hash_is_canonical():
    assert config_hash({"a": 1, "b": [1.0, 2]}) == config_hash({"b": [1.0, 2], "a": 1})
    assert config_hash({"a": (1, 2)}) == config_hash({"a": [1, 2]})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
    assert len(config_hash({})) == 16


def test_provenance_is_filled():
    cv = code_version()
    assert cv.version
    assert cv.commit is None or len(cv.commit) == 40
    pv = package_versions()
    assert pv["torch"] and pv["numpy"] and pv["gymnasium"] and pv["python"]


def test_tuples_in_configs_survive_the_round_trip(tmp_path):
    rec = full_record(algo_config={"hidden": (64, 64), "nested": {"t": (1, (2, 3))}})
    assert RunRecord.load(rec.save(tmp_path / "r.json")) == rec


def test_atomic_write_never_replaces_a_folder_with_a_file(tmp_path):
    from offshift.atomic import write_text_atomic

    folder = tmp_path / "x.json"
    folder.mkdir()
    (folder / "keep.txt").write_text("x")
    with pytest.raises(IsADirectoryError):
        write_text_atomic(folder, "{}", overwrite=True)
    assert (folder / "keep.txt").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]  # no temporary left behind


def test_cpu_identity_reads_the_first_processor_and_tolerates_no_file(tmp_path):
    from offshift.records import cpu_identity, host_kind

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel name\t: Xeon X\n\n"
                    "processor\t: 1\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel name\t: EPYC\n")
    got = cpu_identity(str(info))
    assert got == {"cpu_vendor": "GenuineIntel", "cpu_family": "6", "cpu_model_name": "Xeon X"}
    assert host_kind({**got, "cpu_capability": "AVX2"}) == "GenuineIntel family 6 AVX2"
    assert cpu_identity(str(tmp_path / "absent")) == {"cpu_vendor": None, "cpu_family": None, "cpu_model_name": None}

"""The public API, pinned: every package's ``__all__``, resolvable, and import-light where promised.

A change to a package's exports must change this file too: that is the point. Add the new
name here (and to the package docstring), or say in the commit why a name went away.
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pytest

import owdl_mesh

PINNED: dict[str, list[str]] = {
    "owdl_mesh": [
        'Budget', 'BudgetPolicy', 'Card', 'ContinualLearner', 'Discovery',
        'ExperimentConfig', 'InProcessRunner', 'KINDS', 'LearningConfig', 'Ledger',
        'LedgerEntry', 'LocalTeacher', 'MLPLocalizer', 'OwdlError', 'PROTOCOL_VERSION',
        'PolicyConfig', 'QuestionerProgram', 'SampleSet', 'SandboxRunner', 'TeacherLink',
        'TeacherModel', 'TeacherPeer', 'TeacherService', 'TransferResult', 'ViewPrior',
        'WorldConfig', 'ZenohTeacher', '__version__', 'load_questioner', 'load_world',
        'reconcile', 'run_experiment',
    ],
    "owdl_mesh.cli": [],
    "owdl_mesh.experiment": [
        'ExperimentConfig', 'ExperimentResults', 'INIT_ROUTES', 'PAPER_SCHEMES',
        'TEACHER_TYPES', 'run_experiment',
    ],
    "owdl_mesh.learning": [
        'ContinualLearner', 'EVENTS', 'Evaluation', 'LearnerEvent', 'LearningConfig',
        'Plan', 'PseudoDataset', 'StageReport', 'TeacherChoice', 'TrustConfig', 'Verdict',
        'ViewPrior', 'balance', 'choose_teachers', 'distil', 'evaluate', 'judge', 'kd_loss',
        'rejudge', 'soft_targets',
    ],
    "owdl_mesh.ledger": [
        'LEDGER_SCHEMA_VERSION', 'Ledger', 'LedgerEntry', 'Reconciliation', 'VERDICTS', 'reconcile',
    ],
    "owdl_mesh.localizers": [
        'DEFAULT_RANK_DEPTH', 'LabelOnlyLocalizer', 'Localizer', 'MLPLocalizer',
        'ModelMeta', 'PrototypeLocalizer', 'ReplayBuffer', 'RetrievalLocalizer',
        'SupervisedConfig', 'answers_from_probs', 'answers_from_ranking', 'top1',
        'validate_answers', 'validate_questions',
    ],
    "owdl_mesh.mesh": [
        'BudgetPolicy', 'Context', 'Discovery', 'FairQueue', 'MeshClient',
        'PROTOCOL_VERSION', 'PolicyConfig', 'Reply', 'RequesterLimits', 'TeacherPeer',
        'ZenohOptions', 'ZenohTeacher', 'add_zenoh_arguments', 'alive_robots',
        'load_policy', 'open_session',
    ],
    "owdl_mesh.perception": [
        'CATEGORIES', 'FrontEnd', 'GCN', 'SceneGraph', 'Segmenter', 'Thresholds', 'build_scene_graph',
        'build_scene_graphs', 'category_map', 'check_label_map', 'khot_from_ranking',
        'khot_rrf', 'load_segmenter', 'predict_probs', 'random_rr', 'segment', 'train_gcn',
    ],
    "owdl_mesh.places": [
        'PlaceGrid', 'draw_classes_in_charge',
    ],
    "owdl_mesh.qkit": [  # the questioner authors' contract (it runs in the sandbox too)
        "DEFAULT_RANK_PRIOR", "Teacher", "ask_in_batches", "balanced_take", "best_per_class",
        "consistency", "decode_view_prior", "diverse_best_per_class", "empty_answers", "entropy",
        "khot_from_ranking", "local_moves", "lookalike_rankings", "promote", "question_rankings",
        "random_rr", "rank_in_class", "round_robin", "top1",
    ],
    "owdl_mesh.sandbox": [
        'LAYERS', 'SandboxConfig', 'SandboxPool', 'SandboxRunner',
    ],
    "owdl_mesh.service": [
        'AllowList', 'Assembler', 'BudgetPolicy', 'CHUNK_BYTES', 'CallNext', 'Context',
        'Handler', 'Inbox', 'LocalTeacher', 'LocalizeReply', 'LocalizeRows', 'MAX_REQUEST_BYTES',
        'Mod', 'PerTransfer', 'PolicyConfig', 'Reply', 'Request', 'RequesterLimits',
        'RequireBound', 'TeacherService', 'TransferCaps', 'TransferReply', 'Usage',
        'Window', 'compose', 'decode_frame', 'decode_request', 'encode_request',
        'encode_result', 'error_frame', 'load_policy', 'new_transfer_id', 'run_transfer',
        'serve_transfer', 'transfer_body',
    ],
    "owdl_mesh.testing": [],
    "owdl_mesh.transfer": [
        'Budget', 'CODECS', 'Card', 'Codec', 'InProcessRunner', 'KINDS', 'KIND_RICHNESS',
        'QuestionRecord', 'QuestionerProgram', 'Runner', 'SampleSet', 'TeacherHandle',
        'TeacherLink', 'TeacherModel', 'TransferResult', 'builtin_questioners',
        'choose_questioner', 'load_questioner', 'pick_kind', 'refusal', 'register_codec',
    ],
    "owdl_mesh.world": [
        'ALL_SESSIONS', 'EMBEDDING_SESSION', 'FeatureSet', 'NCLTConfig', 'TEST_SESSION',
        'TRAINING_SESSIONS', 'World', 'WorldConfig', 'cached_world', 'default_cache_dir',
        'load_nclt', 'load_world', 'tiny_world',
    ],
}


def _packages() -> list[str]:
    return ["owdl_mesh"] + sorted(m.name for m in pkgutil.iter_modules(owdl_mesh.__path__, "owdl_mesh.")
                                  if m.ispkg)


def test_every_package_is_pinned():
    assert sorted(PINNED) == _packages()


@pytest.mark.parametrize("package", sorted(PINNED))
def test_exports_are_pinned_and_resolve(package):
    mod = importlib.import_module(package)
    assert sorted(mod.__all__) == PINNED[package]
    assert len(set(mod.__all__)) == len(mod.__all__), "an export is listed twice"
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"{package}.{name}"


@pytest.mark.parametrize("module", ["owdl_mesh", "owdl_mesh.qkit", "owdl_mesh.transfer",
                                    "owdl_mesh.perception", "owdl_mesh.localizers"])
def test_light_packages_import_no_torch_or_zenoh(module):
    code = (f"import sys, {module}; heavy = sorted(m for m in ('torch', 'zenoh') if m in sys.modules); "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"{module} imports {out.stdout.strip()}"


def test_unknown_names_raise_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        owdl_mesh.Nope  # noqa: B018


def test_every_package_ships_in_the_wheel():
    """A subpackage missing from pyproject's explicit list would vanish from installs."""
    from pathlib import Path

    import tomllib

    root = Path(owdl_mesh.__file__).parent.parent
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {"owdl_mesh"} | {m.name for m in pkgutil.walk_packages(owdl_mesh.__path__, "owdl_mesh.")
                               if m.ispkg}
    assert on_disk - listed == set()


def test_the_mesh_reexports_the_services_policy():
    from owdl_mesh.mesh import BudgetPolicy as A
    from owdl_mesh.service import BudgetPolicy

    assert A is BudgetPolicy


#: Modules whose names are a contract of their own: spec for anyone speaking the wire,
#: errors for anyone catching what the package raises (the codes travel too:
#: tests/unit/test_error_codes.py). qkit, the questioner authors' contract, is a package
#: and pinned above.
PINNED_MODULES: dict[str, list[str]] = {
    "owdl_mesh.errors": [
        "AccessDenied", "BudgetError", "BudgetExceeded", "BudgetRefused", "Busy", "Cancelled",
        "ConfigError", "DataError", "DecodeError", "DuplicateRobot", "FeatureSpaceMismatch",
        "ImageError", "InboxError", "KindUnavailable", "LabelMapError", "LearningError",
        "LedgerCorrupt", "LedgerError", "LedgerTampered", "MeshError", "MeshTimeout",
        "ModelError", "NCLTError", "OversizeError", "OwdlError", "PeerUnavailable",
        "QuestionerCheckError", "QuestionerCrashed", "QuestionerError", "QuestionerLoadError",
        "ReceiptError", "ReceiptMismatch", "ReceiptUnknown", "RemoteError", "SandboxError",
        "SandboxMemory", "SandboxProtocolError", "SandboxTimeout", "SandboxUnavailable",
        "SandboxViolation", "SegmenterError", "SelectionError", "TeacherRefused", "TrustError",
        "VersionError", "WireError", "WorldError", "error_for_code",
    ],
    "owdl_mesh.spec": ["FEATURES", "ID_PATTERN", "KINDS", "KIND_RICHNESS", "MAX_PARAMS_BYTES",
                       "MAX_QUESTION_ABS", "MAX_SOURCE_BYTES", "OPS", "PROTO", "PROTOCOL_VERSION",
                       "RANK_DEPTH", "RECEIPT_WINDOW_S", "RRF_K", "WIRE_VERSIONS", "is_id"],
}


@pytest.mark.parametrize("module", sorted(PINNED_MODULES))
def test_contract_modules_are_pinned(module):
    mod = importlib.import_module(module)
    assert sorted(mod.__all__) == PINNED_MODULES[module]
    assert all(getattr(mod, n) is not None for n in mod.__all__)

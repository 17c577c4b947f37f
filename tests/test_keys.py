"""Cache keys: a stage trained by other code is never reused as this code's."""

import sys

from safepred.keys import source_digest
from safepred.staging import TRAINING_CODE


def test_the_training_code_is_part_of_a_stage_key(tmp_path, monkeypatch):
    package = tmp_path / "trainpkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "loss.py").write_text("def loss(x):\n    return x\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    compute = source_digest.__wrapped__  # the cached one is fixed for a process
    before = compute("trainpkg")
    assert compute("trainpkg") == before  # stable
    (package / "loss.py").write_text("def loss(x):\n    return 2 * x\n")
    assert compute("trainpkg") != before  # a changed loss is other code
    sys.modules.pop("trainpkg", None)
    # every package whose code decides a stage's weights is in its key
    assert {"safepred.staging", "safepred.models", "safepred.tasks",
            "safepred.data"} <= set(TRAINING_CODE)
    assert len(source_digest(*TRAINING_CODE)) == 16

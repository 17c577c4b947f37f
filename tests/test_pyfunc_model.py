"""The pyfunc model: bad requests get the monitor's one-line message, in Python and served."""

import numpy as np
import pytest

from safepred.errors import DataError
from safepred.models import MonolithicCNN
from safepred.monitor import SafetyMonitor
from safepred.pyfunc_model import SafepredModel


def _model():
    model = SafepredModel()
    model.monitor = SafetyMonitor(MonolithicCNN(2, 16, 2), [5, 10], 3, 16, 2)
    return model


GOOD = {"images": np.zeros((2, 3, 16, 16, 3), np.uint8), "actions": np.zeros((2, 3, 2))}


@pytest.mark.parametrize("bad, says", [
    ({"images": GOOD["images"]}, "no 'actions'"),
    ({"actions": GOOD["actions"]}, "no 'images'"),
    (GOOD["images"], "pass a dict"),
    ({"images": GOOD["images"][:0], "actions": GOOD["actions"][:0]}, "batch of 0"),
    ({"images": GOOD["images"], "actions": np.zeros((3, 3, 2))}, "actions must have shape"),
    ({"images": 5, "actions": GOOD["actions"]}, r"images must be an array of windows"),
    ({"images": None, "actions": GOOD["actions"]}, r"images must be an array of windows"),
    ({"images": {}, "actions": GOOD["actions"]}, r"images must be an array of windows"),
])
def test_a_bad_request_is_one_line_naming_the_problem(bad, says, monkeypatch):
    model = _model()
    assert len(model.predict(None, GOOD)) == 4
    with pytest.raises(DataError, match=says) as err:
        model.predict(None, bad)
    assert "\n" not in str(err.value)
    # served (MLflow's scoring server sets this): a 400 with that line and no traceback
    from mlflow.exceptions import MlflowException

    monkeypatch.setenv("_MLFLOW_IS_IN_SERVING_ENVIRONMENT", "true")
    with pytest.raises(MlflowException, match=says) as served:
        model.predict(None, bad)
    assert served.value.get_http_status_code() == 400
    body = served.value.serialize_as_json()
    assert "stack_trace" not in body and "Traceback" not in body


def test_an_internal_error_is_served_as_one_line_that_says_unsafe(monkeypatch):
    """Not the request's fault: the served answer still carries no traceback or path."""
    from mlflow.exceptions import MlflowException

    model = _model()

    def broken(images, actions):
        raise RuntimeError("/srv/secret/path.py line 3")

    monkeypatch.setattr(model.monitor, "predict", broken)
    monkeypatch.setenv("_MLFLOW_IS_IN_SERVING_ENVIRONMENT", "true")
    with pytest.raises(MlflowException, match="internal error.*treat as unsafe") as served:
        model.predict(None, GOOD)
    assert served.value.get_http_status_code() == 500  # not the request's fault
    assert "/srv/secret" not in served.value.serialize_as_json()


def test_a_whole_drive_is_answered_as_the_loop_answers_it():
    """4-D images are one drive (a stream): its windows as ``predict_episode`` gives them,
    named by the step they end at; a drive shorter than the window is one clear error."""
    import torch

    from safepred.models import MonolithicSequence

    torch.manual_seed(0)
    model = SafepredModel()
    model.monitor = SafetyMonitor(MonolithicSequence(2, 16, 2, latent_dim=8, hidden=8),
                                  [5, 10], 3, 16, 2)
    model.monitor.set_adaptation("always")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 90, (20, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(size=(20, 2)).astype(np.float32)
    table = model.predict(None, {"images": frames, "actions": actions})
    want = model.monitor.predict_episode(frames, actions)
    assert sorted(set(table["window"])) == list(range(2, 20))
    got = table.pivot(index="window", columns="horizon", values="p_safe").to_numpy()
    assert np.allclose(got, want["p_safe"]) and table["adapted"].any()
    with pytest.raises(DataError, match="shorter than the model's window"):
        model.predict(None, {"images": frames[:2], "actions": actions[:2]})

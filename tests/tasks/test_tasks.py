import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from safepred.errors import DataError
from safepred.models import (
    CompositeImagePredictor,
    CompositeLatentPredictor,
    MonolithicCNN,
    MonolithicSequence,
)
from safepred.tasks import SafetyTask, task_for

HORIZONS = [2, 4]
M, S, A, D = 3, 32, 2, 16


class Synthetic(Dataset):
    """Random windows carrying every field any stage reads."""

    def __init__(self, n_out=1, tokens=4, codebook=64):
        g = torch.Generator().manual_seed(0)
        self.items = [{
            "images": torch.rand(M, 3, S, S, generator=g),
            "actions": torch.rand(M, A, generator=g),
            "labels": torch.randint(0, 2, (len(HORIZONS),), generator=g).float(),
            "latents": torch.randn(M, D, generator=g),
            "future": torch.randn(len(HORIZONS), n_out, D, generator=g),
            "future_codes": torch.randint(0, codebook, (len(HORIZONS), n_out, tokens),
                                          generator=g),
        } for _ in range(8)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


class EvalSynthetic(Synthetic):
    def __getitem__(self, i):
        item = dict(self.items[i])
        item["labels"] = item["labels"][:1]
        return item


def task(predictor=MonolithicCNN, **kwargs) -> SafetyTask:
    """The one task around a predictor of the family, sized for the synthetic data."""
    if predictor is not MonolithicCNN:
        kwargs.setdefault("latent_dim", D)
    return task_for(predictor(len(HORIZONS), S, A, **kwargs), HORIZONS)


TASKS = [
    lambda: task(),
    lambda: task(MonolithicSequence, kind="lstm"),
    lambda: task(MonolithicSequence, kind="bilstm"),
    lambda: task(MonolithicSequence, kind="transformer"),
    lambda: task(CompositeLatentPredictor, forecaster="lstm"),
    lambda: task(CompositeLatentPredictor, forecaster="bilstm", out_steps=2),
    lambda: task(CompositeLatentPredictor, forecaster="transformer"),
    lambda: task(CompositeLatentPredictor, forecaster="vq_transformer"),
    lambda: task(CompositeImagePredictor, forecaster="lstm"),
]


@pytest.mark.parametrize("make", TASKS)
def test_every_stage_trains_one_step_and_predicts_the_right_shape(make):
    task = make()  # noqa: F811
    n_out = task.out_steps
    for stage in task.stages:
        task.stage = stage
        before = [p.detach().clone() for p in task.stage_parameters()]
        # the batch the declaration asks for: labelled steps or windows, images or latents
        ds = EvalSynthetic(n_out) if stage.samples == "steps" else Synthetic(n_out)
        if stage.reads == "latents" and stage.samples == "steps":
            ds.items = [dict(it, latents=it["latents"][:n_out]) for it in ds.items]
        if stage.reads == "images":
            ds.items = [{k: v for k, v in it.items() if k != "latents"} for it in ds.items]
        trainer = L.Trainer(fast_dev_run=1, logger=False, enable_progress_bar=False,
                            enable_model_summary=False, accelerator="cpu")
        trainer.fit(task, DataLoader(ds, batch_size=4), DataLoader(ds, batch_size=4))
        after = list(task.stage_parameters())
        assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True)), \
            stage.name
    task.eval()
    out = task.predictor.predict_proba(torch.rand(5, M, 3, S, S), torch.rand(5, M, A))
    assert out.shape == (5, len(HORIZONS)) and ((out >= 0) & (out <= 1)).all()


def test_frozen_encoder_does_not_change_in_later_stages():
    seq = task(MonolithicSequence)
    seq.stage = "predictor"
    enc = [p.detach().clone() for p in seq.predictor.encoder.parameters()]
    ds = Synthetic()
    trainer = L.Trainer(fast_dev_run=2, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu")
    trainer.fit(seq, DataLoader(ds, batch_size=4), DataLoader(ds, batch_size=4))
    assert all(torch.equal(a, b) for a, b in zip(enc, seq.predictor.encoder.parameters(),
                                                  strict=True))


def test_nan_in_a_batch_is_a_clear_error():
    cnn = task()
    batch = Synthetic().items[0]
    batch = {k: v[None] for k, v in batch.items()}
    batch["images"][0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(DataError, match="NaN.*'images'"):
        cnn.training_step(batch, 0)


def test_stage_specs_cover_only_what_decides_each_stage():
    """Changing the evaluator keeps the encoder's and forecaster's keys (so fit reuses them)."""
    a = task(CompositeLatentPredictor, evaluator_hidden=8)
    b = task(CompositeLatentPredictor, evaluator_hidden=16)
    assert a.stage_spec("encoder") == b.stage_spec("encoder")
    assert a.stage_spec("forecaster") == b.stage_spec("forecaster")
    assert a.stage_spec("evaluator") != b.stage_spec("evaluator")
    assert a.stage_inputs("evaluator") == ("encoder",)  # trained on true latents
    c = task(CompositeLatentPredictor, kl_weight=0.5)
    assert c.stage_spec("encoder") != a.stage_spec("encoder")
    image = task(CompositeImagePredictor)
    assert image.stage_inputs("evaluator") == ()  # trained on real frames
    assert image.stage_inputs("forecaster") == ("encoder",)
    # the same VAE settings give the same encoder key under another pipeline
    seq = task(MonolithicSequence)
    assert seq.stage_spec("encoder") == a.stage_spec("encoder")
    assert task().stage_inputs("predictor") == ()


def test_each_family_has_its_own_task_and_a_predictor_of_ones_own_its_declared_stages():
    """A predictor is trained by its family's LightningModule (``task_for``), which no
    other family's task stands in for; a predictor of a new family that declares its
    own stages is trained by the shared base."""
    from safepred.models import (
        CompositeImagePredictor,
        CompositeLatentPredictor,
        MonolithicCNN,
        MonolithicSequence,
        SafetyPredictor,
    )
    from safepred.tasks import CompositeImageTask, CompositeLatentTask, MonolithicTask
    from safepred.tasks.stages import ENCODER, LATENT_PREDICTOR

    for predictor, family in ((MonolithicCNN, MonolithicTask),
                              (MonolithicSequence, MonolithicTask),
                              (CompositeLatentPredictor, CompositeLatentTask),
                              (CompositeImagePredictor, CompositeImageTask)):
        made = task_for(predictor(len(HORIZONS), S, A), HORIZONS)
        assert type(made) is family
        with pytest.raises(ValueError, match=f"trained by {family.__name__}"):
            SafetyTask(predictor(len(HORIZONS), S, A), HORIZONS)
    with pytest.raises(ValueError, match="trained by CompositeLatentTask"):
        MonolithicTask(CompositeLatentPredictor(len(HORIZONS), S, A), HORIZONS)

    class Own(MonolithicSequence):  # a new family: its own stages, the shared task
        task = "safepred.tasks.SafetyTask"
        stages = (ENCODER, LATENT_PREDICTOR)

    own = task_for(Own(len(HORIZONS), S, A, latent_dim=8), HORIZONS)
    assert type(own) is SafetyTask and [s.name for s in own.stages] == ["encoder", "predictor"]
    assert [s.name for s in task_for(SafetyPredictor(len(HORIZONS), S, A), HORIZONS).stages] \
        == ["predictor"]


def test_stages_are_declared_by_the_family():
    """Every family declares its predictors' stages; a stage that reads latents comes
    after one that trains the encoder, and only declared names can be set."""
    for make in TASKS:
        made = make()
        names = [s.name for s in made.stages]
        assert len(set(names)) == len(names)
        for i, stage in enumerate(made.stages):
            assert set(stage.after) <= set(names[:i])
            if stage.reads == "latents":
                assert "encoder" in stage.after
            assert stage.parameters(made.predictor)
    cnn = task()
    with pytest.raises(ValueError, match="no stage 'encoder'"):
        cnn.stage = "encoder"


def test_state_supervision_on_a_store_without_true_states_is_one_clear_error(tmp_path):
    """A real car's tubs record no state: state_weight > 0 there is refused before any
    training, naming the setting and the fix."""
    from safepred.data.datamodule import SequenceDataModule
    from safepred.errors import ConfigError
    from safepred.staging import train_stages
    from tests.data.test_datamodule import _store

    _store(tmp_path / "tubs", [30] * 30)  # states all 0
    dm = SequenceDataModule(str(tmp_path / "tubs"), window=3, horizons=HORIZONS)
    t = task_for(MonolithicSequence(len(HORIZONS), 16, A, latent_dim=8, state_weight=1.0),
                   HORIZONS)
    with pytest.raises(ConfigError, match=r"state_weight is 1.0, but the store .* records "
                                          r"no true states .*: set it to 0"):
        train_stages(t, dm, lambda callbacks, epochs: None, tmp_path / "stages", {})
    assert not (tmp_path / "stages").exists()

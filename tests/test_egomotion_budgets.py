"""Finetuning iterations by label budget: the same for every method, longer for larger labelled sets."""
import numpy as np
import pytest

import features.egomotion.digits_evaluate as evaluate
from features.egomotion.budgets import FIT_EXPONENT, finetune_iterations, get_budget, get_protocol
from features.egomotion.digits_evaluate import Training, finetune_digits
from features.egomotion.digits_data import sklearn_digits
from features.egomotion.networks import digit_bcnn


@pytest.mark.parametrize("protocol", ["seed", "tuned"])
def test_iterations_grow_beyond_the_labels_the_budget_fits(protocol):
    budget = get_budget("quick", get_protocol(protocol))
    base, fits = budget.finetune_iterations, budget.finetune_fits
    assert [finetune_iterations(budget, n) for n in (1, 100, fits)] == [base] * 3  # the budget fits these already
    previous = base
    for k in range(1, 6):  # doubling the labelled set multiplies the iterations by 2 ** FIT_EXPONENT
        n = fits * 2**k
        its = finetune_iterations(budget, n)
        assert its > previous
        assert base * 2 ** (FIT_EXPONENT * k) <= its < base * 2 ** (FIT_EXPONENT * k) + 1
        previous = its


def test_every_protocol_sees_the_same_examples_and_the_paper_budget_keeps_the_seeds():
    seed, tuned = (get_budget("quick", get_protocol(p)) for p in ("seed", "tuned"))
    assert seed.finetune_batch != tuned.finetune_batch
    for n in (100, 1000, 10_000, 60_000):
        examples = [finetune_iterations(b, n) * b.finetune_batch for b in (seed, tuned)]
        assert abs(examples[0] - examples[1]) <= max(seed.finetune_batch, tuned.finetune_batch)
    paper = get_budget("paper", get_protocol("seed"))
    assert [finetune_iterations(paper, n) for n in (100, 300, 1000, 10_000)] == [4000] * 4  # the seed's 4K


def test_each_label_budget_trains_every_method_for_its_own_iterations(monkeypatch):
    seen = []
    real = evaluate._train_classifier

    def spy(model, batch_fn, n, training, *args):
        seen.append((n, training.iterations))
        return real(model, batch_fn, n, training, *args)

    monkeypatch.setattr(evaluate, "_train_classifier", spy)
    data = sklearn_digits()
    trainings = {20: Training(1, 8, 1e-3), 40: Training(3, 8, 1e-3)}
    runs = finetune_digits({"scratch": None, "egomotion": digit_bcnn()}, data.train_images, data.train_labels,
                           data.test_images[:30], data.test_labels[:30], trainings, runs=2, progress=False)
    assert sorted(set(seen)) == [(20, 1), (40, 3)] and len(seen) == 2 * 2 * 2  # 2 methods x 2 budgets x 2 runs
    assert {(r.method, r.n_labels, r.iterations) for r in runs} == {
        (m, n, t.iterations) for m in ("scratch", "egomotion") for n, t in trainings.items()
    }
    assert all(np.isfinite(r.train_error) for r in runs)


@pytest.mark.parametrize("scratch", [False, True])
def test_a_checkpoint_is_the_shorter_run_itself(scratch):
    # bench/egomotion_fit.py reads every iteration count off one run: under the constant schedule the errors after
    # i iterations of a longer run must be those of a run of i iterations (same seed), exactly
    data = sklearn_digits()
    x, y = data.train_images[:60], data.train_labels[:60]
    xt, yt = data.test_images[:40], data.test_labels[:40]
    if scratch:
        def fit(iterations, checkpoints=()):
            return evaluate.train_scratch(x, y, xt, yt, Training(iterations, 16, 0.01, "sgd", "constant"), 3,
                                          checkpoints=checkpoints)
    else:
        base = digit_bcnn()
        f, ft = evaluate.extract_features(base, x), evaluate.extract_features(base, xt)
        f, ft = f / f.square().mean().sqrt(), ft / f.square().mean().sqrt()

        def fit(iterations, checkpoints=()):
            return evaluate.finetune_frozen(f, y, ft, yt, Training(iterations, 16, 0.01, "sgd", "constant"), 3,
                                            checkpoints=checkpoints)
    long = fit(12, checkpoints=(2, 5, 12, 40))
    assert sorted(long.at) == [2, 5]  # the run's own length and counts past it are not checkpoints
    for i in (2, 5):
        short = fit(i)
        assert (long.at[i].train, long.at[i].test) == (short.train, short.test)
    assert (long.at[2].train, long.at[5].train) != (long.train, long.train)  # the checkpoints are not the end


# ---------------------------------------------------------------- the stopping rule (issue 39, --until-fit)


def test_keeps_fitting_decides_on_training_error_alone():
    from features.egomotion.digits_evaluate import keeps_fitting

    assert keeps_fitting(None, 0.05) and not keeps_fitting(None, 0.0)  # a first count goes on unless it fits
    assert keeps_fitting(0.05, 0.03)  # 2 points better: double again
    assert not keeps_fitting(0.0304, 0.0300)  # 0.04 points: no better
    assert not keeps_fitting(0.05, 0.0)  # fitted


def _frozen_run(doublings, iterations, labels_seed=0, n=200, checkpoints=()):
    """A head on fixed features: separable (labels from the features) or not (labels_seed != 0: random labels)."""
    import numpy as np
    import torch

    from features.egomotion.digits_evaluate import Training, finetune_frozen

    rng = np.random.default_rng(0)
    features = torch.as_tensor(rng.standard_normal((n + 100, 32)), dtype=torch.float32)
    labels = features[:, :10].argmax(1).numpy() if labels_seed == 0 else \
        np.random.default_rng(labels_seed).integers(0, 10, n + 100)
    return finetune_frozen(features[:n], labels[:n], features[n:], labels[n:],
                           Training(iterations, 32, 0.05, "sgd", "constant", doublings), seed=1,
                           checkpoints=checkpoints)


def test_the_stopping_rule_stops_where_a_plain_run_of_that_length_ends():
    """Under the constant schedule a run the rule stops at c is a run of c iterations: same errors, bit for bit."""
    ruled = _frozen_run(doublings=6, iterations=25)
    assert 25 <= ruled.iterations < 25 * 2**6 and ruled.iterations in {25 * 2**k for k in range(7)}
    plain = _frozen_run(doublings=0, iterations=ruled.iterations)
    assert (ruled.test, ruled.train) == (plain.test, plain.train)
    assert plain.iterations == ruled.iterations
    # and where it stopped, the doubling before gained less than FIT_GAIN or the digits were fitted
    from features.egomotion.budgets import FIT_GAIN

    at = _frozen_run(doublings=0, iterations=ruled.iterations * 2,
                     checkpoints=[ruled.iterations // 2, ruled.iterations]).at
    before = at[ruled.iterations // 2].train if ruled.iterations > 25 else None
    assert at[ruled.iterations].train == 0 or (before is not None and before - at[ruled.iterations].train < FIT_GAIN)


def test_the_stopping_rule_doubles_while_the_head_does_not_fit():
    """Random labels on 600 digits with a few iterations: the head keeps improving, so the rule goes on doubling,
    and never past its cap."""
    short = _frozen_run(doublings=2, iterations=4, labels_seed=7, n=600)
    assert short.iterations == 16  # 4 -> 8 -> 16: the cap, each doubling still lowering the training error


def test_the_stopping_rule_needs_the_constant_schedule():
    from features.egomotion.digits_evaluate import Training, finetune_frozen
    import numpy as np
    import torch

    x = torch.zeros(20, 4)
    with pytest.raises(ValueError, match="constant"):
        finetune_frozen(x, np.zeros(20, int), x, np.zeros(20, int), Training(5, 4, 0.01, "sgd", "warmup-step", 2), 0)

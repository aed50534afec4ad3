"""Stored programs: what a run stores is what the next one runs, keyed by every part it
was built from; a damaged entry or an unwritable folder costs a warning, never a run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reddeform_jax as rd
from reddeform_jax._app.programs import OPTIONS, ProgramStore, build


def _function(scale):
    table = np.arange(6.0).reshape(2, 3)  # closed over: a constant of the program

    def fn(x):
        return {"y": scale * x @ table, "total": jnp.sum(x)}

    return fn


def test_a_stored_program_gives_what_it_was_built_from(tmp_path):
    store = ProgramStore(tmp_path)
    key = store.key("test", 2.0)
    x = np.array([[1.0, 2.0], [3.0, 4.0]])
    built = build(_function(2.0), (x,), {"nodes": 7, "warnings": ["w"]}, store, key)
    loaded = store.load(key)
    assert loaded is not None
    assert loaded.facts == {"nodes": 7, "warnings": ["w"], OPTIONS: rd.compile_options()}
    expected = _function(2.0)(x)
    for program in (built, loaded):
        out = program.run(x)
        np.testing.assert_allclose(out["y"], expected["y"])
        assert isinstance(out["total"], np.ndarray) and float(out["total"]) == 10.0
    other = np.array([[0.5, 0.0], [0.0, 0.5]])  # the arguments vary, the program does not
    np.testing.assert_allclose(loaded.run(other)["y"], _function(2.0)(other)["y"])
    assert store.load(store.key("test", 3.0)) is None


def test_a_program_compiles_with_its_options_built_stored_or_loaded(tmp_path):
    """The compile options reach XLA on every path: an option XLA does not know fails
    the first run of the program as built (stored or not) and as loaded."""
    bogus = {"xla_no_such_compile_option": 1}
    store = ProgramStore(tmp_path)
    key = store.key("options")
    x = np.ones((2, 2))
    built = build(_function(1.0), (x,), {}, store, key, options=bogus)
    loaded = store.load(key)
    assert loaded.facts[OPTIONS] == {**rd.compile_options(), **bogus}  # the library's too
    for program in (built, loaded, build(_function(1.0), (x,), {}, None, options=bogus)):
        with pytest.raises(Exception, match="No such compile option"):
            program.run(x)


def test_a_program_with_a_host_callback_runs_unstored_with_a_warning(tmp_path):
    store = ProgramStore(tmp_path)
    x = np.ones((2, 2))

    def fn(x):
        shape = jax.ShapeDtypeStruct(x.shape, x.dtype)
        return {"y": jax.pure_callback(lambda a: 2 * np.asarray(a), shape, x)}

    with pytest.warns(UserWarning, match="not stored"):
        program = build(fn, (x,), {}, store, store.key("callback"))
    np.testing.assert_allclose(program.run(x)["y"], 2 * x)
    assert store.load(store.key("callback")) is None and not list(tmp_path.iterdir())


def test_the_key_follows_every_part(tmp_path):
    store = ProgramStore(tmp_path)
    a = np.arange(6.0).reshape(2, 3)
    same = [store.key("deform", a, {"nodes": 5, "weight": "gaussian"}),
            store.key("deform", a.copy(), {"weight": "gaussian", "nodes": 5})]
    assert same[0] == same[1]
    changed = [
        store.key("demo", a, {"nodes": 5, "weight": "gaussian"}),
        store.key("deform", a + 1e-12, {"nodes": 5, "weight": "gaussian"}),
        store.key("deform", a.astype(np.float32), {"nodes": 5, "weight": "gaussian"}),
        store.key("deform", a.reshape(3, 2), {"nodes": 5, "weight": "gaussian"}),
        store.key("deform", a, {"nodes": 6, "weight": "gaussian"}),
        store.key("deform", a, {"nodes": 5, "weight": "wendland"}),
        store.key("deform", a, {"nodes": 5, "weight": None}),
        store.key("deform", a, {"nodes": "5", "weight": "gaussian"}),
    ]
    assert len(set(changed + same[:1])) == len(changed) + 1
    with pytest.raises(TypeError, match="cannot key"):
        store.key(object())


def test_a_damaged_entry_is_ignored_and_replaced(tmp_path):
    store = ProgramStore(tmp_path)
    key = store.key("damaged")
    tmp_path.joinpath(f"{key}.program").write_bytes(b'{"nodes": 1}\nnot a program')
    with pytest.warns(UserWarning, match="unreadable stored program"):
        assert store.load(key) is None
    x = np.ones((2, 2))
    build(_function(1.0), (x,), {}, store, key)
    assert store.load(key) is not None
    assert [p.name for p in tmp_path.iterdir()] == [f"{key}.program"]  # no temporary left


def test_an_unwritable_folder_costs_a_warning_not_the_run(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    store = ProgramStore(blocker / "programs")  # its parent is a file: cannot be created
    x = np.ones((2, 2))
    with pytest.warns(UserWarning, match="could not store"):
        program = build(_function(1.0), (x,), {}, store, store.key("x"))
    np.testing.assert_allclose(program.run(x)["y"], _function(1.0)(x)["y"])


def test_errors_of_the_computation_are_raised_as_they_are(tmp_path):
    def fn(x):
        raise ValueError("bad handles")

    with pytest.raises(ValueError, match="bad handles"):
        build(fn, (np.ones(3),), {}, ProgramStore(tmp_path), "k")
    assert not list(tmp_path.iterdir())

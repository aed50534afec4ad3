"""The command line's XLA flags (`reddeform_jax._app.compiler`)."""

from reddeform_jax._app import compiler


def test_the_flag_is_added_where_jaxlib_has_it():
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=1"}
    assert compiler._jaxlib_knows(compiler.FUSION_EMITTERS)  # the jaxlib these tests run on
    assert compiler.use_fast_cpu_compiles(env)
    assert env["XLA_FLAGS"].split() == [
        "--xla_backend_optimization_level=1", "--xla_cpu_use_fusion_emitters=false"]


def test_the_flag_is_not_doubled():
    """Where it is already there (as a second call finds it), it is not added again."""
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"}
    assert compiler.use_fast_cpu_compiles(env)
    assert env["XLA_FLAGS"].count(compiler.FUSION_EMITTERS) == 1


def test_a_users_own_setting_wins():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert not compiler.use_fast_cpu_compiles(env)
    assert env == {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}


def test_a_flag_this_jaxlib_lacks_is_never_set(monkeypatch):
    assert not compiler._jaxlib_knows("xla_cpu_no_such_flag_in_any_xla")
    monkeypatch.setattr(compiler, "FUSION_EMITTERS", "xla_cpu_no_such_flag_in_any_xla")
    env = {}
    assert not compiler.use_fast_cpu_compiles(env)
    assert env == {}


def test_small_models_compile_without_llvm_optimisations():
    level = {"xla_backend_optimization_level": 0}
    assert compiler.program_options(200) == level
    assert compiler.program_options(compiler.SMALL_MODEL) == level
    assert compiler.program_options(compiler.SMALL_MODEL + 1) == {}


def test_small_commands_compile_every_program_quickly():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=false"}
    assert compiler.use_quick_compiles(3485, 200, env)
    assert env["XLA_FLAGS"].split() == [
        "--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"]
    assert compiler.use_quick_compiles(3485, 200, env)  # a second call adds nothing
    assert env["XLA_FLAGS"].count(compiler.BACKEND_LEVEL) == 1
    assert compiler.use_quick_compiles(compiler.SMALL_MESH, compiler.SMALL_MODEL, {})


def test_large_commands_and_a_users_own_level_keep_their_optimisations():
    for size in ((compiler.SMALL_MESH + 1, 200), (3485, compiler.SMALL_MODEL + 1)):
        env = {}
        assert not compiler.use_quick_compiles(*size, env)
        assert env == {}
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=2"}
    assert not compiler.use_quick_compiles(3485, 200, env)
    assert env == {"XLA_FLAGS": "--xla_backend_optimization_level=2"}

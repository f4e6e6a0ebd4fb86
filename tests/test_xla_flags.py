"""phajax's XLA flags: opt-in by env, merged into XLA_FLAGS, the user's own value wins."""

from phajax import xla_flags


def test_defaults_are_added_to_the_users_flags_and_a_users_value_wins():
    env = {"PHAJAX_XLA_DEFAULTS": "1", "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xla_flags.configure(env)
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2 --xla_cpu_prefer_vector_width=512"
    env = {"PHAJAX_XLA_DEFAULTS": "1", "XLA_FLAGS": "--xla_cpu_prefer_vector_width=256"}
    xla_flags.configure(env)
    assert env["XLA_FLAGS"] == "--xla_cpu_prefer_vector_width=256"
    env = {"PHAJAX_XLA_DEFAULTS": "1"}
    xla_flags.configure(env)
    assert env["XLA_FLAGS"] == "--xla_cpu_prefer_vector_width=512"
    assert xla_flags.merged(env["XLA_FLAGS"]) == env["XLA_FLAGS"]  # idempotent


def test_without_opting_in_xla_flags_are_left_alone():
    for env in ({"PHAJAX_XLA_DEFAULTS": "0", "XLA_FLAGS": "--foo"}, {"XLA_FLAGS": "--foo"}):
        before = dict(env)
        assert not xla_flags.configure(env)
        assert env == before


def test_the_command_makes_one_host_device_per_core_unless_the_user_set_a_count():
    env = {"XLA_FLAGS": "--foo"}
    assert xla_flags.host_devices(env)
    assert env["XLA_FLAGS"] == f"--foo --xla_force_host_platform_device_count={xla_flags.usable_cores()}"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    xla_flags.host_devices(env)
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=1"  # the user's count wins
    env = {}
    xla_flags.host_devices(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={xla_flags.usable_cores()}"


def test_the_commands_compilation_cache_folder_follows_the_users_environment():
    assert xla_flags.compilation_cache({"JAX_COMPILATION_CACHE_DIR": ""}) is None  # turned off
    assert xla_flags.compilation_cache({"JAX_COMPILATION_CACHE_DIR": "/x/y"}) == "/x/y"
    assert xla_flags.compilation_cache({"XDG_CACHE_HOME": "/c"}) == "/c/phajax/xla"

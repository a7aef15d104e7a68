"""The platform a result was made on: two CPUs that share a model name are not one platform."""

from residual_bench.protocol import platform


def test_a_cpu_is_named_by_its_identity_not_only_its_model_name():
    here = platform.signature()
    assert set(platform.FIELDS) <= set(here) and here["cpu_id"]
    assert platform.difference(here) is None
    # a virtualised CPU's model name ("AMD EPYC") can hide another family / vector unit
    # (two candidates, so that one differs from whatever CPU runs this test)
    ids = ("AuthenticAMD family 25 model 1 stepping 1; sse4_2 avx avx2 fma f16c",
           "AuthenticAMD family 25 model 17 stepping 1; sse4_2 avx avx2 fma f16c avx512f")
    other = dict(here, cpu_id=next(i for i in ids if i != here["cpu_id"]))
    assert platform.difference(other) == (f"cpu_id {other['cpu_id']!r} stored, {here['cpu_id']!r} here")
    # results recorded before the identity was: made elsewhere, wherever they are re-run
    old = {k: v for k, v in here.items() if k != "cpu_id"}
    assert platform.difference(old) == "cpu_id not recorded"
    assert platform.difference({}) == "platform not recorded"

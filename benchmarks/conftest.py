"""pytest-benchmark setup of the per-op suites: options, the config parametrization, shared
inputs, the timing helper, and crossdepth_ops' machine info in the results JSON.

Options: ``--bench-large`` (or CROSSDEPTH_BENCH_LARGE=1) adds the 4x and 1M configs;
``--bench-device cuda|cpu`` (default: cuda when available); ``--bench-rounds N`` timed rounds.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import pytest
import torch

from benchmarks import measure
from benchmarks.inputs import BenchInputs, make_inputs
from benchmarks.measure import measure_peak_extra, synchronize

SMALL_CONFIGS = ("paper", "paper_b4", "2x")
LARGE_CONFIGS = ("4x", "1M")
LARGE_ENV = "CROSSDEPTH_BENCH_LARGE"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("crossdepth_ops benchmarks")
    group.addoption("--bench-large", action="store_true", default=False,
                    help=f"also run the 4x and 1M configs (or set {LARGE_ENV}=1)")
    group.addoption("--bench-device", choices=("cuda", "cpu"), default=None,
                    help="device of the benchmarks (default: cuda when available)")
    group.addoption("--bench-rounds", type=int, default=5, help="timed rounds per benchmark")


def _device(config: pytest.Config) -> torch.device:
    name = config.getoption("--bench-device")
    if name == "cuda" and not torch.cuda.is_available():
        raise pytest.UsageError("--bench-device cuda: torch reports no CUDA device")
    return torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "config_name" in metafunc.fixturenames:
        large = metafunc.config.getoption("--bench-large") or \
            os.environ.get(LARGE_ENV, "") not in ("", "0")
        metafunc.parametrize("config_name", SMALL_CONFIGS + (LARGE_CONFIGS if large else ()))


def pytest_benchmark_update_machine_info(config: pytest.Config, machine_info: dict) -> None:
    machine_info["crossdepth_ops"] = measure.machine_info(_device(config))


@pytest.fixture(scope="session")
def bench_device(pytestconfig: pytest.Config) -> torch.device:
    return _device(pytestconfig)


@pytest.fixture(scope="session")
def bench_inputs(bench_device: torch.device) -> Callable[[str, torch.dtype], BenchInputs]:
    """Factory (config, dtype) -> BenchInputs; the two most recent are cached (the large
    configs hold gigabytes)."""
    cache: OrderedDict[tuple[str, torch.dtype], BenchInputs] = OrderedDict()

    def get(config: str, dtype: torch.dtype) -> BenchInputs:
        key = (config, dtype)
        if key not in cache:
            while len(cache) >= 2:
                cache.popitem(last=False)
            cache[key] = make_inputs(config, bench_device, dtype)
        cache.move_to_end(key)
        return cache[key]

    return get


@pytest.fixture
def require_backend(bench_device: torch.device) -> Callable[[str], None]:
    """require_backend(name): pytest.skip with the registry's reason when backend ``name``
    cannot run on the benchmark device."""
    from crossdepth_ops.ops import registry

    def check(backend: str) -> None:
        reason = registry.backend_unavailable_reason(backend, bench_device)
        if reason is not None:
            pytest.skip(reason)

    return check


@pytest.fixture
def bench_run(benchmark: Any, bench_device: torch.device, pytestconfig: pytest.Config
              ) -> Callable[..., None]:
    """bench_run(fn, **extra): peak extra memory of one call of ``fn`` (separate from the
    timing) into ``benchmark.extra_info`` with ``extra``, then ``fn`` timed with a device
    synchronisation inside the benchmarked callable."""

    def run(fn: Callable[[], Any], **extra: Any) -> None:
        fn()  # warm-up: compilation, kernel loading, allocator caches
        peak, _ = measure_peak_extra(fn, bench_device)
        benchmark.extra_info.update(extra, device=bench_device.type, peak_extra_bytes=peak)

        def synced() -> None:
            fn()
            synchronize(bench_device)

        benchmark.pedantic(synced, rounds=pytestconfig.getoption("--bench-rounds"),
                           warmup_rounds=1, iterations=1)

    return run

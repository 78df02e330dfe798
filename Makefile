VENV ?= .venv
# pytest workers (pytest-xdist): 2 halves the suite's wall time on CI's 2 cores
JOBS ?= 2
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-old-kernels bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/p2v demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -q -n $(JOBS)

# ridge, distributed, extraction, Gabor, egomotion and determinism with torch's default
# (non-vectorised) kernels, oneDNN capped at AVX2 and OpenBLAS's Haswell kernels
OLD_KERNELS := ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=AVX2 OPENBLAS_CORETYPE=Haswell
SENSITIVE := tests/test_ridge.py tests/test_ridge_new_data.py tests/test_distributed.py tests/test_extract.py \
	tests/test_gabor.py tests/test_convnet.py tests/test_egomotion_losses.py tests/test_egomotion_pairs.py \
	tests/test_egomotion_notation.py tests/test_egomotion_mnist.py tests/test_interruption.py tests/test_hardware.py

test-old-kernels: $(STAMP)
	$(OLD_KERNELS) $(PY) -m pytest -q -n $(JOBS) $(SENSITIVE)

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[bench]'
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) demo_out bench_out

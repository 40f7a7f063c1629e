# Two commands do all set-up on a fresh machine (see README):  make demo  ·  make test
# Both create (or reuse) .venv/ and install what they need. torch is pinned to a wheel that lies on
# this machine's disk; timm needs torchvision, which pairs with torch 2.14.1 here.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
TORCH  := torch==2.14.1 torchvision==0.29.1
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[test]'
	# UniCeption (MapAnything's blocks): its declared deps pull a CUDA torch, rerun, minio — install bare.
	$(PY) -m pip install -q --no-deps uniception==0.1.7
	# DINOv2's own model code (PyPI), so UniCeption's DINOv2 encoder can be built offline in the tests.
	$(PY) -m pip install -q --no-deps dinov2==0.0.1.dev2
	# Depth Anything 3 (PyPI; its declared deps pull xformers / a CUDA torch): bare, plus what its model code imports.
	$(PY) -m pip install -q --no-deps depth-anything-3==0.1.1
	$(PY) -m pip install -q addict==2.4.0 omegaconf==2.3.1 antlr4-python3-runtime==4.9.3 hydra-core==1.3.8
	# SAM2 and SAM3 for `maskattn segment` (PyPI; their declared deps pull a CUDA torch): bare, SAM2's sdist built
	# without its CUDA extension against the torch above, plus what their code imports (hydra-core is above).
	SAM2_BUILD_CUDA=0 $(PY) -m pip install -q --no-deps --no-build-isolation sam2==1.1.0
	$(PY) -m pip install -q --no-deps sam3==0.1.4 iopath==0.1.10 portalocker==4.4.2 ftfy==6.3.1 wcwidth==0.9.6
	# roma (rotations), imported by DUSt3R / MASt3R / MonST3R, whose code comes from checkouts (docs/MODELS.md): bare.
	$(PY) -m pip install -q --no-deps roma==1.8.0
	# lightning-utilities: Fast3R's model module imports its logger from it (the rest of Lightning is not needed).
	$(PY) -m pip install -q --no-deps lightning-utilities==0.15.3
	touch $(STAMP)

demo: $(STAMP)
	$(PY) examples/demo.py

# The suite, then its bit-identity tests again under other kernels (one thread, channels-last images): a test that
# passes only because two kernels agree on this CPU fails here too, on any machine (tests/conftest.py).
test: $(STAMP)
	$(PY) -m pytest src tests
	MASKATTN_TEST_THREADS=1 MASKATTN_TEST_LAYOUT=channels_last $(PY) -m pytest tests -m exactness -p no:cacheprovider

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis

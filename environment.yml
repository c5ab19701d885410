# conda env create -f environment.yml && conda activate hmdlib && pip install -e ".[test,ray,onnx]"
# Keep in sync with pyproject.toml (tests/test_packaging.py checks it).
name: hmdlib
channels:
  - pytorch
  - conda-forge
dependencies:
  - python>=3.10
  - pytorch>=2.1,<3
  - numpy>=1.24
  - scipy>=1.10
  - matplotlib>=3.7
  - pandas>=1.5
  - seaborn>=0.13
  - emcee>=3.1
  - pyro-ppl>=1.9
  - arviz>=0.20
  - corner>=2.2
  - tqdm>=4.65
  - jupyterlab>=4.0
  - ipykernel>=6.25
  - pytest>=7.4
  - nbval>=0.11
  - hypothesis>=6.80
  - ruff>=0.5
  - pyyaml>=6
  - tomli>=2
  - pip
  - pip:
      - roma>=1.4
      - ray>=2.40  # the sweep's Ray backend (the optional extra "ray"); on PyPI as ray
      - onnx>=1.17  # the optional extra "onnx": the streaming step exported to ONNX
      - onnxruntime>=1.20
      - onnxscript>=0.5  # the dynamo exporter (export_streaming_onnx(..., dynamo=True))

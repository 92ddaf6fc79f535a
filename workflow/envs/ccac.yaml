# Software environment of every rule (used only with `snakemake --sdm conda`).
# The default way to run the workflow is from the project's virtual environment, where the
# `ccac` console script is installed (`pip install -e .`); see config/README.md.
# With conda, the package itself must still be installed into this environment
# (e.g. `pip install -e .` from the repository root after the environment is created),
# because Snakemake builds the environment from a copy of this file.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - numpy>=1.26
  - pandas>=2.1
  - pyarrow>=14
  - matplotlib>=3.8
  - h5py>=3.9
  - tqdm>=4.66
  - pyyaml>=6
  - pip:
      - torch==2.13.0
      - gymnasium>=0.28.1
      - bullet-safety-gym>=1.4.0

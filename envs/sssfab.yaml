# Conda environment of the workflow's jobs (snakemake --sdm conda). The pins are those of
# pyproject.toml's dependencies; keep the two in step.
name: sssfab
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - pip:
      - snakemake==9.27.1
      - numpy==2.4.6
      - scipy==1.17.1
      - scikit-learn==1.9.1
      - nlopt==2.11.0
      - openexr==3.5.3
      - pyopencl==2026.1.5
      - pocl-binary-distribution==3.0
      - pmcxcl==0.7.5
      - matplotlib==3.11.2
      - pyyaml==6.0.4
      - jsonschema==4.26.0
      - cadquery==2.8.0
      - cadquery-ocp==7.9.3.1.1
      - trimesh==5.2.4
      - manifold3d==3.5.5
      - pillow==13.0.0

# Workflow profile for a SLURM cluster (snakemake-executor-plugin-slurm):
#
#   export SSSFAB_SLURM_PARTITION=<partition>    # or leave unset: the cluster's default partition
#   snakemake --workflow-profile profiles/slurm --configfile config/mill.yaml
#
# Run it on the cluster's login node, in a directory on a file system the
# compute nodes share, from an environment with sssfab and the plugin
# installed that the nodes see at the same path: each job runs that
# environment's python (`<python> -m snakemake`) on its node.
# Settings given on the command line override those below.

executor: slurm

# At most this many jobs queued or running at once; raise it for big sweeps if
# your site allows.
jobs: 50

# Seconds to wait for a job's outputs to appear on the submitting node after
# the job ends (network file systems lag).
latency-wait: 60

# A failed job is submitted once more before the run stops (a lost node, a
# file system hiccup); a genuine error fails twice.
retries: 1

# Resources of rules that declare none. The rules in workflow/rules/*.smk
# declare their own threads (sbatch --cpus-per-task), mem_mb (--mem, MB) and
# runtime (--time, minutes), measured on the sample configs with headroom;
# override them per rule under set-resources if your inputs are much larger.
default-resources:
  # The partition (sbatch -p): $SSSFAB_SLURM_PARTITION if set, else none, so
  # that the cluster's default partition is used. To fix it here instead,
  # replace the expression by a name in both kinds of quotes, "'compute'"
  # (values are read as Python expressions; the inner quotes keep a name
  # such as all from meaning something else).
  slurm_partition: "__import__('os').environ.get('SSSFAB_SLURM_PARTITION', '')"
  # Most clusters charge jobs to an account (sbatch -A); without one the
  # plugin guesses from your recent jobs. Uncomment and set yours:
  # slurm_account: "'my_project'"
  mem_mb: 2000
  runtime: 30

# Per-rule overrides. Stages that run the OpenCL diffusion solver on a GPU
# (the heterogeneous path, not in this repository yet) will declare
# `gpu=1` in their rule; the plugin turns `gpu: N` into `sbatch --gpus=N`,
# and with `gpu_model: <type>` into `--gpus=<type>:N`, where <type> is the GRES
# type your cluster gives its GPUs (`sinfo -o "%P %G"` lists them). Use either
# gpu/gpu_model or `gres: "'gpu:<type>:N'"` (sbatch --gres), never both;
# cpus_per_gpu gives --cpus-per-gpu. Anything else sbatch needs goes into
# slurm_extra. For example:
#
# set-resources:
#   optimize:
#     slurm_partition: "'gpu'"
#     gpu: 1
#     gpu_model: "'a100'"
#     cpus_per_gpu: 4
#     mem_mb: 16000
#     runtime: 120
#     slurm_extra: "'--qos=gpu'"
#
# and for a CPU stage that needs more than its rule declares:
#
# set-resources:
#   gamut:
#     mem_mb: 8000
#     runtime: 60

# Clusters without an accounting database (slurmdbd), where `sacct` fails:
# query job states with squeue instead. This needs the cluster's MinJobAge
# (scontrol show config) to be at least 3 times the first status check delay
# (40 s unless slurm-init-seconds-before-status-checks says otherwise).
# slurm-status-command: squeue

# Jobs that fail at once with "srun: fatal: Could not establish a configuration
# source": your site points to its slurm.conf with SLURM_CONF, which the
# plugin's job step (snakemake-executor-plugin-slurm-jobstep 0.6.1) removes
# before it calls srun inside the job. Put an `srun` first on PATH that sets
# SLURM_CONF and runs the real one (tests/test_slurm.py does), or ask for the
# config in /etc/slurm or SLURM's configless mode.

# After an interrupted run, outputs left incomplete are made again by the next run.
rerun-incomplete: true

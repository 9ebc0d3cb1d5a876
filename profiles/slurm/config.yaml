# Snakemake workflow profile: run the flight DAG on a SLURM cluster through
# snakemake-executor-plugin-slurm (pinned in requirements.lock). See docs/slurm.md.
#
#   insar-baseline run FLIGHT.yaml --profile profiles/slurm
#   snakemake --workflow-profile profiles/slurm --configfile FLIGHT.yaml
#
# Account and partition: set them for YOUR cluster, either in the environment
#   export INSAR_SLURM_ACCOUNT=myproject INSAR_SLURM_PARTITION=compute
# or by replacing the two `?if` blocks under default-resources with plain lines
#   slurm_account: myproject
#   slurm_partition: compute
# Unset, the plugin guesses the account from your recent jobs (sacct) and sbatch uses the
# cluster's default partition.
#
# Every job runs Snakemake again on its node (`--executor slurm-jobstep`): the nodes must see this
# repository at the same path, the same .venv, and the flight's bags and output_dir
# (a shared filesystem).
__use_yte__: true
__definitions__:
  - import os

executor: slurm
jobs: 100                     # at most this many jobs queued/running in SLURM at once
latency-wait: 60              # shared filesystems may show a job's outputs late
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true

# The plugin polls `sacct` for job states. Its defaults (first check after 40 s, then every
# 10 s and more) make a small flight wait minutes between jobs; these made the two-job test
# workflow take 28 s instead of 2 min. On a busy shared cluster you may raise them.
slurm-init-seconds-before-status-checks: 1
seconds-between-status-checks: 2

default-resources:
  mem_mb: 1000
  runtime: 30                 # minutes (sbatch --time)
  ?if os.environ.get("INSAR_SLURM_ACCOUNT"):
    slurm_account: ?os.environ["INSAR_SLURM_ACCOUNT"]
  ?if os.environ.get("INSAR_SLURM_PARTITION"):
    slurm_partition: ?os.environ["INSAR_SLURM_PARTITION"]

# Per rule (all rules are single-threaded; threads -> --cpus-per-task). Sized for a four-hour
# flight: every stage streams, so memory does not grow with flight length; runtime does, roughly
# linearly (docs/slurm.md). measure_frames runs once per side and time chunk.
set-resources:
  estimate_nominal:           # and the side's ranges first (step decode_ranges)
    mem_mb: 2000
    runtime: 30
  measure_frames:
    mem_mb: 2000
    runtime: 60
  chain_frames:
    mem_mb: 2000
    runtime: 30
  hash_inputs:                # SHA-256 of the small inputs (config, calibration, SBET, pulses)
    mem_mb: 1000
    runtime: 30
  hash_bag_file:              # SHA-256 of one bag file (and MCAP chunk CRCs): ~1 GB/s
    mem_mb: 1000
    runtime: 240
  unpack_bag:                 # SHA-256 + decompressing copy of one compressed ROS 1 part
    mem_mb: 2000
    runtime: 480
  write_products:
    mem_mb: 4000
    runtime: 60
  write_report:
    mem_mb: 2000
    runtime: 30

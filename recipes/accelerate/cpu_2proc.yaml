# Two CPU processes with DDP over gloo (what the 2-process test runs; same as
# `ACCELERATE_USE_CPU=1 accelerate launch --multi_gpu --num_processes 2`). Set training.batch_size to half the
# single-process value for the same global batch.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
use_cpu: true
num_machines: 1
num_processes: 2
mixed_precision: 'no'

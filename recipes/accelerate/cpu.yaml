# One CPU process (this machine, tests, smoke runs).
#   accelerate launch --config_file recipes/accelerate/cpu.yaml recipes/finetune.py --config ...
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
use_cpu: true
num_machines: 1
num_processes: 1
mixed_precision: 'no'

# One CPU process (this machine, tests, smoke runs).
#   accelerate launch --config_file recipes/accelerate/cpu.yaml --num_cpu_threads_per_process 2 \
#       recipes/finetune.py --config ...
# A config file cannot hold the thread count: without the flag (or OMP_NUM_THREADS) accelerate picks one per
# physical core and warns that it did.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
use_cpu: true
num_machines: 1
num_processes: 1
mixed_precision: 'no'

# One GPU, bf16 autocast (weights and optimiser state stay fp32).
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
gpu_ids: '0'
num_machines: 1
num_processes: 1
mixed_precision: bf16

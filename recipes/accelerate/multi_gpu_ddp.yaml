# DDP on 8 GPUs of one node, bf16 autocast. Fits models that fit one GPU with their optimiser state (the sim
# and small models); the 7B run needs FSDP (fsdp_8gpu.yaml) or ZeRO-3 (deepspeed_zero3.yaml).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
gpu_ids: all
num_machines: 1
num_processes: 8
mixed_precision: bf16

# DeepSpeed ZeRO-3 on 8 GPUs, bf16 (parameters, gradients and optimiser state partitioned). DeepSpeed clips
# the gradients itself (gradient_clipping = optim.max_grad_norm) and owns gradient accumulation: use
# training.gradient_accumulation_steps=1 (the recipe refuses anything else under DeepSpeed). At export the
# full 16-bit weights are gathered (zero3_save_16bit_model). Needs `pip install deepspeed`.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
num_machines: 1
num_processes: 8
mixed_precision: bf16
deepspeed_config:
  zero_stage: 3
  zero3_init_flag: false
  zero3_save_16bit_model: true
  offload_optimizer_device: none
  offload_param_device: none
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0

# The paper's setup (architecture.md §7): 8 GPUs, one sample per GPU, bf16, FSDP hybrid shard (shard inside a
# node, replicate across nodes: on one node it shards across all 8), one FSDP unit per decoder layer (and per
# SigLIP encoder layer), activation checkpointing of those units.
#   accelerate launch --config_file recipes/accelerate/fsdp_8gpu.yaml recipes/finetune.py \
#       --config recipes/configs/vega_7b_navsim.yaml
# use_orig_params keeps per-parameter names, which the EMA and LoRA (peft) need; the EMA then holds each
# process's shard and is gathered into a full state dict at export.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
mixed_precision: bf16
fsdp_config:
  fsdp_version: 1
  fsdp_reshard_after_forward: HYBRID_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: VegaDecoderLayer,SiglipEncoderLayer
  fsdp_activation_checkpointing: true
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_forward_prefetch: false
  fsdp_use_orig_params: true
  fsdp_sync_module_states: true
  fsdp_cpu_ram_efficient_loading: true
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT

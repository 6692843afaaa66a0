# LoRA fine-tuning (peft) of Vega-7B on InstructScene: adapters on the projections of the act and gen experts
# only (the und expert, the ViT and the embeddings stay frozen), plus the small action heads trained in full
# (they are fresh in a BAGEL initialisation). The export merges the EMA adapter into the base weights and also
# keeps the adapter (pipeline/lora_adapter, loadable with PeftModel.from_pretrained).
#   accelerate launch --config_file recipes/accelerate/multi_gpu_ddp.yaml recipes/finetune.py \
#       --config recipes/configs/lora.yaml
base: vega_7b_navsim.yaml
lora:
  enabled: true
  r: 16
  alpha: 32
  dropout: 0.0
  experts: [act, gen]
  modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
  modules_to_save: [act2embed, embed2act, action_time_embedder]
# Adapters tolerate (and need) a larger rate than full fine-tuning.
optim:
  lr: 1.0e-4
model:
  activation_checkpointing: true
training:
  output_dir: outputs/vega_7b_lora
export:
  name: vega-7b-navsim-lora

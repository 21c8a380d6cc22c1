# Zero-shot TTS at Voicebox's scale (Le et al. 2023; the paper's tab:speech setting): 24-layer, 16-head,
# 1024-dim Transformer with U-Net skips (~330M parameters), 100-bin log-mels at 16 kHz (hop 160 = 100 frames/s as
# Voicebox; its 80-bin/24 kHz Encodec front-end is not reproduced), trained on an audiobook corpus given as
# webdataset shards of (flac, json) with MFA phone alignments in the json (see datamodules/mel.py).
#   gf fit -c configs/tts/voicebox.yaml --data.init_args.shards '/data/librilight/train-{000000..004095}.tar' \
#       --data.init_args.val_shards '/data/librilight/val-{000000..000007}.tar' --trainer.num_nodes 4
# Voicebox: 500k updates, 240k frames per GPU-batch on 32 GPUs, peak lr 1e-4 with 5k warm-up steps, p_uncond 0.2.
seed_everything: 0
trainer:
  default_root_dir: runs/tts/voicebox
  max_steps: 500000
  max_epochs: -1
  accelerator: gpu
  devices: 8
  num_nodes: 4
  strategy: ddp
  precision: auto  # bf16-mixed where the device runs bf16 natively, else 32-true
  gradient_clip_val: 0.2
  log_every_n_steps: 100
  val_check_interval: 10000
  check_val_every_n_epoch: null
  limit_val_batches: 50
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${...default_root_dir}
      name: logs
  callbacks:
    # before EMAWeightAveraging, so that it scores the EMA weights (which that callback swaps out at validation end)
    - class_path: tasks.tts.callbacks.WERCallback
      init_args:
        every_n_steps: 50000
        num_utterances: 32
        sampling: {}  # the model's sampling (model.init_args.sampling: midpoint 16 steps, w 1.8)
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.9999
        update_starting_at_step: 4999  # zero-based in Lightning: the EMA starts at optimizer step 5000
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 10000
        save_top_k: -1
model:
  class_path: tasks.tts.module.TTSFlowModule
  init_args:
    scheduler: null  # FM-OT
    net:
      class_path: gf.nets.voicebox.VoiceboxNet
      init_args:
        n_mels: ${.....data.init_args.frontend.n_mels}
        num_phones: 256
        d_model: 1024
        num_layers: 24
        num_heads: 16
        ff_mult: 4
        dropout: 0.1
    p_uncond: 0.2
    p_text_only: 0.1
    mask_fraction: [0.7, 1.0]
    duration_dim: 512
    duration_layers: 8
    duration_heads: 8
    duration_dropout: 0.1
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0001
        weight_decay: 0.01
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.LinearLR
      init_args:
        start_factor: 0.0002
        total_iters: 5000
    sampling:
      solver: midpoint
      steps: 16  # midpoint: NFE 32
      guidance: 1.8
data:
  class_path: datamodules.mel.MelDataModule
  init_args:
    shards: /data/tts/train-{000000..004095}.tar
    val_shards: /data/tts/val-{000000..000007}.tar
    frontend:
      sample_rate: 16000
      n_fft: 640
      win_length: 640
      hop_length: 160
      n_mels: 100
      f_min: 0.0
      f_max: 8000.0
    batch_size: 32
    max_frames: 1600
    num_workers: 8
    seed: 0

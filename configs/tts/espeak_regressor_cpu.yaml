# The TTS error split's regressor (issue 37, docs/tts.md "Where the error comes from"): configs/tts/espeak_cpu.yaml's
# net, data, conditioning, dropout, optimizer and steps, trained by mean squared error to the mel instead of the
# flow-matching loss (gf.training.regression.RegressionObjective: the net sees t = 0 and x = 0 and learns
# E[mel | phones, context]); it samples with solver regress (one forward, no noise). What the conditioning alone
# gives, at the flow's compute:
#   gf fit -c configs/tts/espeak_regressor_cpu.yaml
#   gf evaluate --task tts --ckpt runs/tts/espeak_regressor_cpu --mode continuation,text-only --guidance 1
seed_everything: 0
trainer:
  default_root_dir: runs/tts/espeak_regressor_cpu
  # max_time is a safety stop only: Lightning stops there without writing a checkpoint, so the newest is the last
  # every_n_train_steps one.
  max_steps: 2500
  max_time: "00:01:30:00"
  max_epochs: -1
  accelerator: auto
  devices: 1
  precision: auto
  gradient_clip_val: 1.0
  log_every_n_steps: 25
  val_check_interval: 500
  check_val_every_n_epoch: null
  limit_val_batches: 4
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: ${...default_root_dir}
      name: logs
  callbacks:
    # before EMAWeightAveraging, so that it scores the EMA weights (which that callback swaps out at validation end);
    # its val/wer history is the recipe's learning curve (tools/tts_results.sh curve)
    - class_path: tasks.tts.callbacks.WERCallback
      init_args:
        every_n_steps: 1000
        num_utterances: 24
        sampling: {solver: regress, guidance: 1.0}  # the regressor's prediction
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.999
        update_starting_at_step: 499  # zero-based in Lightning: the EMA starts at optimizer step 500
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 500
        save_top_k: -1
model:
  class_path: tasks.tts.module.TTSFlowModule
  init_args:
    scheduler: null  # FM-OT: alpha_t = t, sigma_t = 1 - t
    net:
      class_path: gf.nets.voicebox.VoiceboxNet
      init_args:
        n_mels: ${.....data.init_args.frontend.n_mels}
        num_phones: 128
        d_model: 192
        num_layers: 6
        num_heads: 4
        ff_mult: 4
        dropout: 0.0
    p_uncond: 0.2  # text and context dropped together, per sample
    p_text_only: 0.1
    mask_fraction: [0.4, 1.0]
    train_time: logit_normal:0:1
    duration_dim: 128
    duration_layers: 3
    duration_heads: 4
    duration_dropout: 0.1
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0005
        weight_decay: 0.01
    lr_scheduler:
      class_path: torch.optim.lr_scheduler.OneCycleLR
      init_args:
        max_lr: 0.0005
        total_steps: ${.....trainer.max_steps}
        pct_start: 0.05  # linear warmup over the first 5 % of the steps, then cosine decay
        anneal_strategy: cos
        cycle_momentum: false
        div_factor: 25.0
        final_div_factor: 100.0
    objective:
      class_path: gf.training.regression.RegressionObjective
    sampling:  # gf sample's defaults: the prediction (w = 1; CFG on the two predictions with --guidance)
      solver: regress
      steps: 1
      guidance: 1.0
data:
  class_path: datamodules.mel.MelDataModule
  init_args:
    manifest: data/tts/espeak/manifest.jsonl
    frontend:
      sample_rate: 16000
      n_fft: 1024
      win_length: 1024
      hop_length: 256
      n_mels: 100
      f_min: 0.0
      f_max: 8000.0
    batch_size: 8
    max_frames: 704
    join: 4
    num_workers: 0
    seed: 0

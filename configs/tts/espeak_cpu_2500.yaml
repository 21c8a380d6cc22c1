# The first CPU recipe (kept as the comparison row of results/README.md's TTS table; configs/tts/espeak_cpu.yaml is
# the current one): 2,500 steps of 16 single-utterance crops of <= 256 frames (4.1 s), context <= 30 %, constant lr.
# Zero-shot TTS on the eSpeak NG corpus made by tools/make_tts_corpus.py: a Voicebox-style infilling guided flow
# (FM-OT) with frame-aligned phones and a jointly trained duration model, sized for 2 CPU cores (<= 60 min).
#   python tools/make_tts_corpus.py --out data/tts/espeak            (~1 min: 4,000 + 100 + 120 utterances)
#   gf fit -c configs/tts/espeak_cpu.yaml [--data.init_args.manifest data/tts/espeak/manifest.jsonl]
#   gf evaluate --task tts --ckpt runs/tts/espeak_cpu --mode continuation --prompt-seconds 3 \
#       --guidance 1.0,1.4,1.8,2.2,2.6,3.0 --nfe 32 --solver midpoint --out results/tts/continuation
# The mel front-end (data.init_args.frontend) is stored in the checkpoint and shared with the vocoder.
seed_everything: 0
trainer:
  default_root_dir: runs/tts/espeak_cpu_2500
  # 2,500 steps took 55 min on 2 cores here (0.9-1.0 it/s with the cache built). max_time is a safety stop only:
  # Lightning stops there without writing a checkpoint, so the newest is the last every_n_train_steps one.
  max_steps: 2500
  max_time: "00:00:58:00"
  max_epochs: -1
  accelerator: auto
  devices: 1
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
    # before EMAWeightAveraging, so that it scores the EMA weights (which that callback swaps out at validation end)
    - class_path: tasks.tts.callbacks.WERCallback
      init_args:
        every_n_steps: 1500
        num_utterances: 8
        sampling: {steps: 8}  # model.init_args.sampling (midpoint, w 2) with 8 steps: NFE 16
    - class_path: gf.ema.EMAWeightAveraging
      init_args:
        decay: 0.999
        update_starting_at_step: 499  # zero-based in Lightning: the EMA starts at optimizer step 500
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: ${....default_root_dir}/checkpoints
        save_last: true
        every_n_train_steps: 250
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
    mask_fraction: [0.7, 1.0]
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
      class_path: torch.optim.lr_scheduler.LinearLR
      init_args:
        start_factor: 0.01
        total_iters: 300
    sampling:
      solver: midpoint
      steps: 16  # midpoint: NFE 32
      guidance: 2.0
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
    batch_size: 16
    max_frames: 256
    num_workers: 0
    seed: 0

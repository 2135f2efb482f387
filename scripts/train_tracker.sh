#!/usr/bin/env bash
# Train the diffusion-policy camera tracker (paper Sec. IV-B) with lerobot-train, offline, on CPU.
#
#   scripts/train_tracker.sh [OUTPUT_DIR] [STEPS] [DATASET_ROOT] [extra lerobot-train args...]
#
# DATASET_ROOT holds state-only demonstrations, recorded with --state-only (and, for a tracker that
# recovers from its own errors, with DART noise: policies.teleop.record --perturb-rot-deg 4
# --perturb-pos-mm 15), or a state-only copy of recorded ones (the wrist video feature
# removed with lerobot's own tool, so the policy is conditioned on poses only, as in the paper):
#   lerobot-edit-dataset --repo_id local/activepose_tracking --root data/activepose_tracking \
#     --new_repo_id local/activepose_tracking_state --new_root data/activepose_tracking_state \
#     --operation.type remove_feature --operation.feature_names "['observation.images.wrist']"
#
# Policy: the activepose_diffusion plugin (policies/tracking/lerobot_policy: LeRobot's diffusion
# policy with every pose expressed in the current flange frame, --policy.relative_frame=flange,
# and Alg. 2's last-k_h execution), its
# defaults the paper's: H = n_obs_steps = 5 frames of (observation.state = bTe,
# observation.environment_state = bTo + validity), both xyz + R6D; LeRobot's action horizon
# starts at the oldest observed frame, so K = 10 future poses need horizon = (H - 1) + K = 14,
# which the one-level U-Net (down_dims=[128], downsampling factor 2) accepts. Epsilon-prediction
# MSE (Eq. 5), 100 training timesteps, DDIM with 10 steps at inference. Positions are scaled by the
# model (relative ones cannot use the dataset's absolute min/max), R6D is in [-1, 1] already.
# The checkpoint's weights are an exponential moving average of the trained ones (--policy.use_ema,
# on by default; Diffusion Policy's warm-up, power 0.75, max decay 0.9999).
# Timing of Alg. 2's tail: resample the demonstrations to K / k_h = 2 times the control rate
# (python -m policies.teleop.resample --src ROOT --dst ROOT_20HZ --factor 2) and add
# --policy.observation_stride=2: the H observed frames stay one control period apart while the K
# predicted poses are half a period apart, so the executed last k_h are the next k_h periods' poses
# (the shipped checkpoint; policies/tracking/pretrained/diffusion_tracker/README.md).
# Optimiser: AdamW, batch 40, lr 3e-4 (paper); the paper trains 2,000 epochs, far beyond these
# 2 CPU cores: STEPS is the budget actually run (see policies/tracking/pretrained/diffusion_tracker/).
#
# INIT_FROM=<pretrained_model folder> starts from that checkpoint's weights instead of random ones
# (--policy.pretrained_path; the policy config is built from these arguments as for a fresh run,
# so the checkpoint must have the same architecture): how a DAgger round (policies.teleop.record
# --dagger) continues from the learner that drove the recording.
set -euo pipefail
OUT=${1:-outputs/train/diffusion_tracker}
STEPS=${2:-2000}
ROOT=${3:-data/activepose_tracking_state}
shift $(( $# < 3 ? $# : 3 ))
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
# lerobot-train through policies.media: one line instead of torchcodec's traceback where
# FFmpeg's shared libraries are missing (LEROBOT_TRAIN=/path/to/lerobot-train runs it directly).
if [[ -n "${LEROBOT_TRAIN:-}" ]]; then
  TRAIN=("$LEROBOT_TRAIN")
else
  TRAIN=("$(dirname "$0")/../.venv/bin/python" -m policies.media lerobot-train)
fi
POLICY=(--policy.type=activepose_diffusion --policy.relative_frame=flange)
if [[ -n "${INIT_FROM:-}" ]]; then
  [[ -f "$INIT_FROM/config.json" && -f "$INIT_FROM/model.safetensors" ]] || {
    echo "INIT_FROM=$INIT_FROM is not a pretrained_model folder (config.json + model.safetensors)" >&2; exit 2; }
  POLICY+=(--policy.pretrained_path="$INIT_FROM")
fi
exec "${TRAIN[@]}" \
  --dataset.repo_id=local/activepose_tracking_state --dataset.root="$ROOT" \
  --policy.discover_packages_path=policies.tracking.lerobot_policy \
  "${POLICY[@]}" --policy.device=cpu --policy.push_to_hub=false \
  --use_policy_training_preset=false \
  --optimizer.type=adamw --optimizer.lr=3e-4 --optimizer.weight_decay=1e-6 --optimizer.grad_clip_norm=10 \
  --scheduler.type=diffuser --scheduler.name=cosine --scheduler.num_warmup_steps=200 \
  --batch_size=40 --steps="$STEPS" --num_workers=2 --seed=1000 \
  --log_freq=${LOG_FREQ:-100} --save_freq=${SAVE_FREQ:-$STEPS} --env_eval_freq=0 \
  --wandb.enable=false --job_name=diffusion_tracker --output_dir="$OUT" "$@"

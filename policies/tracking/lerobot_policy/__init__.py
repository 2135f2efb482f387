"""LeRobot policy plugin ``activepose_diffusion``: the paper's diffusion tracker as a policy type.

``lerobot-train --policy.discover_packages_path=policies.tracking.lerobot_policy
--policy.type=activepose_diffusion ...`` (see ``scripts/train_tracker.sh``) trains it with
LeRobot's own loop; a checkpoint it writes loads with ``DiffusionTracker(path)``, or in
``lerobot-eval`` (``policies.lerobot_env`` imports this package, so its
``--env.discover_packages_path`` is enough).

It is LeRobot's diffusion policy (the same U-Net, epsilon objective and DDIM sampler) with two
changes, both inside the model so that training, ``select_action`` and our receding-horizon
tracker see exactly the same thing:

* **Relative frames** (:class:`ActivePoseDiffusionConfig`, ``relative_frame``): every pose in
  the observation history and in the action horizon is expressed relative to the *current*
  flange pose and its positions divided by ``translation_scale``: with ``"translation"`` only
  the position is relative (base-frame axes, absolute R6D); with ``"flange"`` the whole pose is
  in the current flange frame, so the model sees the part and its own past motion as the wrist
  camera does; with ``"object"`` the axes are the flange's but the origin is the part's last
  observed position, so the targets say where the camera should be relative to the part. The
  frame's own origin and the current flange rotation are kept absolutely (position centred on
  ``workspace_center``, R6D), so that the model still knows where in the arm's reach it is.
  The policy is thus invariant to where on the table the part is carried -- a base-frame
  model has to see every region of the workspace in the demonstrations (measured: 0 % on
  the parts it was not shown).
* **Execution as in Alg. 2**: ``select_action`` (and so ``lerobot-eval``) executes the *last*
  ``executed_tail`` (``k_h``) poses of the ``K`` predicted ones, time-parameterised from the
  current pose, instead of LeRobot's first ``n_action_steps``. With ``observation_stride = 2`` on
  demonstrations resampled to twice the control rate (:mod:`policies.teleop.resample`) the
  horizon's poses are half a control period apart, so those last ``k_h`` are the poses of the next
  ``k_h`` periods: the demonstrations' own timing.

And one addition to training: an exponential moving average of the weights (``use_ema``, on by
default, diffusers' ``EMAModel`` with Diffusion Policy's warm-up), updated by ``lerobot-train``'s
``policy.update()`` hook after each optimiser step and saved as the checkpoint's weights.
LeRobot's diffusion policy keeps no such average, and its checkpoints taken mid-cosine differ
widely in closed loop (16 / 0 / 15 of 40 quick trials at 3k / 6k / 9k steps).
"""

from .configuration_activepose_diffusion import ActivePoseDiffusionConfig

__all__ = ["ActivePoseDiffusionConfig"]

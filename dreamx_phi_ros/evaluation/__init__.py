"""`dreamx-phi eval`: how well a world model predicts held-out simulator rollouts, and follows plans.

Three measurements against the simulator's ground truth (seeds the training never saw):

1. **Frame quality** on clips of a held-out LeRobot dataset (``--dataset``, converted from
   ``dreamx-phi dataset --held-out`` bags): PSNR and SSIM of every predicted frame k = 0..T against
   the true frame k, for the student (its own few-step sampler), the teacher (``--teacher``,
   ``--teacher-steps`` Euler steps, 50 by default), the copy-observation baseline (frame 0
   repeated) and the action-blind baseline (the student with every PRoPE branch's output
   projection and gripper adapter zeroed, so the plan cannot reach the prediction); as a reference,
   the true clip encoded and decoded by the model's VAE (the autoencoder's share of the error). The clip's
   plan is its measured TCP trajectory with the commanded gripper openings (the reader's
   ``plan.poses`` / ``plan.grippers``), as a planner would give it. Where
   the dataset has object masks, also the PSNR over the object's pixels (:func:`object_psnr`).
2. **Action faithfulness** on candidate sets (``--candidates``, bags of ``dreamx-phi sim
   candidates``): every candidate of a set starts from the same physics state; for each ordered
   pair (i, j) of candidates whose true futures differ (mean absolute difference over frames
   1..T above ``--min-true-diff`` grey levels), the prediction for plan i counts as faithful when
   its mean PSNR over frames 1..T against i's true rollout is higher than against j's. The rate
   is also given per kind of plan i (a model that ignores its plan scores exactly 50 % overall,
   but near 100 % on the kinds whose future is the scene's usual one and near 0 % on the rest).
3. **Plan choice**: per candidate set the goal image is the true frame of a successful
   candidate (the nominal one when it succeeded) at the choice horizon, by default the end of the
   set's recorded future (``--choice-horizon end``: the episode's end, where a candidate's success
   is decided; 6.0-6.5 s after the start for the shipped sets). The model's choice is the
   candidate whose predicted frame there has the highest PSNR against the goal; past the model's
   window (17 frames, 1.6 s) the prediction chains windows, each starting from the previous
   window's last predicted frame (:mod:`dreamx_phi_ros.predictor.chain`). Its simulated success is
   compared with the expected success of a uniformly random choice (the set's success rate).
   Candidates tied at the best score share the choice: the figure is their mean success, a
   uniformly random tie-break (two plans that agree up to the horizon are one input, so their
   predictions are identical; the set's order must not decide). The same figures at the end of
   one window (or at the horizon, if it is shorter) are kept (``window`` per set,
   ``window_plan_choice_success``): at 1.6 s no outcome is decided yet, so they describe the
   first window, not the choice. Two more figures say how hard a
   set is at the horizon: the same rule applied to the simulator's true futures (a perfect
   predictor; the per-set ``same_plan_as_goal`` lists the candidates whose plan up to the horizon
   is the goal's own; ``autoencoded_choice_success`` applies it to those futures encoded and
   decoded by the model's VAE, about the best a transformer on its latents can do), and the
   expected success of a random choice among the goal's
   *look-alikes*, the candidates whose true frame there is within ``--lookalike-psnr`` dB of the
   goal (30 by default: an RMS difference under 8 grey levels, half a 24 dB model's error). Both
   describe the set; neither lowers the bar. The model's own choice among those look-alikes
   (``lookalike_model_choice_success``) is the part of plan choice that needs the object's fate:
   it can beat the random figure only by telling a held grasp from a missed one, where the whole
   set's figure can also be won by ranking an unlike successful plan first (a prediction that does
   not follow that plan, for one). ``chained_psnr_by_frame`` is the chained prediction's
   PSNR against each candidate's own truth, frame by frame: how fast the chain drifts.

Frame k of every input must be k model frame periods after frame 0 (``trained_on.frame_period_s``,
0.1 s for a model that records none): a dataset at another fps, or a set of another plan period,
is measured but warned about, and ``frame_period_s`` in ``results.json`` lists all of them.

Outputs (``--out``, written atomically): ``results.json`` (every figure, per frame and per
clip), ``results.md`` (the table), ``psnr_vs_horizon.png`` and ``contact_sheet.png`` (true frames
over the four predictions of the first clip).

The modules, in the order a run uses them: ``config`` (`EvalConfig`), ``metrics``, ``models``
(the checkpoint, its action-blind copy, its VAE's drawing of the truth), ``frames`` (figure 1),
``candidates`` (figures 2 and 3), ``report`` (plots, tables, bars) and ``command``
(`evaluate` and the command line).
"""

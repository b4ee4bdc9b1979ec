# Ensemble of M MLPs predicting normalized state deltas (paper, section 4.1 and appendix).
name: ensemble
fit: true                   # refit on D every iteration (model=simulator: nothing to fit)
ensemble_size: ${task.ensemble_size}
hidden_sizes: [500, 500]
learn_variance: false
epochs: ${task.epochs}
batch_size: 500
lr: 1.0e-3
fit_dtype: null            # null (float32) or bfloat16 (autocast matmuls, float32 weights)
warm_start: false           # the paper retrains from scratch each iteration (its ablation: little difference)
# Not in the paper: after the epochs, rollout_epochs more of the multi-step loss over windows of
# rollout_steps consecutive transitions (EnsembleDynamics.rollout_loss); 0 fits one step only
rollout_steps: 1
rollout_epochs: 0
validation_fraction: 0.1
augment: ${oc.select:task.augment,null}  # null; baoding: swap_balls (on in task/baoding.yaml); cube: cube_turns_z or cube_turns_zx (pddm_torchrl.loop.make_augmentation)
frame: ${oc.select:task.frame,null}  # null; cube: cube_faces (on in task/cube.yaml), fit and predict in the frame of the cube's nearest face (pddm_torchrl.loop.make_frame)

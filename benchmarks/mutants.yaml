# Mutation testing's catalogue (benchmarks/mutation.py): the mistakes offline RL code has shipped
# with, as edits of our own lines. Each entry: file (a target of benchmarks/mutation.py: a method
# file's name, kit.<module> or shared.<block>), find (text on exactly one of its mutable lines),
# replace (what that text becomes), models (the mistake).
catalogue:
  # --- BC ---
  - {file: bc, find: "return ((state.actor.apply_fn(params, batch.obs) - batch.action) ** 2).mean()", replace: "return -((state.actor.apply_fn(params, batch.obs) - batch.action) ** 2).mean()", models: "behaviour cloning term's sign flipped"}
  - {file: bc, find: "state.actor.apply_fn(params, batch.obs) - batch.action", replace: "state.actor.apply_fn(params, batch.obs) - batch.next_action", models: "regressed onto the wrong action (the next one)"}
  - {file: bc, find: "return jnp.tanh(nn.Dense(self.action_dim)(x))", replace: "return nn.Dense(self.action_dim)(x)", models: "actor output not squashed into the action range"}
  - {file: bc, find: "jax.value_and_grad(actor_loss)(state.actor.params)", replace: "jax.value_and_grad(lambda p: jax.lax.stop_gradient(actor_loss(p)))(state.actor.params)", models: "stop-gradient added to the loss"}
  - {file: bc, find: "return State(state.actor.apply_gradients(grads=grads))", replace: "return State(state.actor)", models: "gradients computed but never applied"}
  # --- TD3-BC ---
  - {file: td3_bc, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: td3_bc, find: "next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)", replace: "next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).max(0)", models: "max over the critics instead of the min (clipped double Q)"}
  - {file: td3_bc, find: "state.critic.apply_fn(state.critic_target, batch.next_obs, next_action)", replace: "state.critic.apply_fn(state.critic.params, batch.next_obs, next_action)", models: "target critic not used"}
  - {file: td3_bc, find: "state.critic.apply_fn(state.critic_target, batch.next_obs, next_action)", replace: "state.critic.apply_fn(state.critic_target, batch.obs, next_action)", models: "target computed at the current observation instead of the next"}
  - {file: td3_bc, find: "next_action = state.actor.apply_fn(state.actor_target, batch.next_obs)", replace: "next_action = state.actor.apply_fn(state.actor.params, batch.next_obs)", models: "target actor not used"}
  - {file: td3_bc, find: "actor_target = optax.incremental_update(actor.params, state.actor_target, args.polyak_step)", replace: "actor_target = state.actor_target", models: "target actor never updated"}
  - {file: td3_bc, find: "state.critic.params, state.critic_target, args.polyak_step", replace: "state.critic_target, state.critic_target, args.polyak_step", models: "target critics never updated"}
  - {file: td3_bc, find: "return -lmbda * q.mean() + ((action - batch.action) ** 2).mean()", replace: "return -lmbda * q.mean() - ((action - batch.action) ** 2).mean()", models: "behaviour cloning term's sign flipped"}
  - {file: td3_bc, find: "lmbda = jax.lax.stop_gradient(args.td3_alpha / (jnp.abs(q).mean() + 1e-7))", replace: "lmbda = args.td3_alpha / (jnp.abs(q).mean() + 1e-7)", models: "stop-gradient removed from lambda (eq. 3)"}
  - {file: td3_bc, find: "noise = jnp.clip(noise, -args.noise_clip, args.noise_clip)", replace: "noise = noise", models: "target policy noise not clipped"}
  # --- IQL ---
  - {file: iql, find: "return jnp.abs(expectile - (diff < 0)) * diff**2", replace: "return jnp.abs(expectile - (diff > 0)) * diff**2", models: "expectile weight inverted (tau on the wrong side)"}
  - {file: iql, find: "next_v = state.value.apply_fn(state.value.params, batch.next_obs)", replace: "next_v = state.value.apply_fn(state.value.params, batch.obs)", models: "value target at the current observation instead of the next"}
  - {file: iql, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_v", replace: "target = batch.reward + args.gamma * next_v", models: "done mask dropped from the bootstrapped target"}
  - {file: iql, find: "q = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)", replace: "q = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).max(0)", models: "max over the critics instead of the min"}
  - {file: iql, find: "q = state.critic.apply_fn(state.critic_target, batch.obs, batch.action).min(0)", replace: "q = state.critic.apply_fn(state.critic.params, batch.obs, batch.action).min(0)", models: "target critics not used for the value's regression"}
  - {file: iql, find: "state.critic.params, state.critic_target, args.polyak_step", replace: "state.critic_target, state.critic_target, args.polyak_step", models: "target critics never updated"}
  - {file: iql, find: "return jnp.minimum(jnp.exp(beta * advantage), clip)", replace: "return jnp.minimum(jnp.exp(-beta * advantage), clip)", models: "AWR weight's sign flipped (worse actions weighted up)"}
  - {file: iql, find: "return jnp.minimum(jnp.exp(beta * advantage), clip)", replace: "return jnp.exp(beta * advantage)", models: "AWR weight not clipped"}
  - {file: iql, find: "return -(weights * log_prob).mean()", replace: "return (weights * log_prob).mean()", models: "actor loss's sign flipped (likelihood minimised)"}
  - {file: iql, find: "log_prob = (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)", replace: "log_prob = (-0.5 * z**2 - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)", models: "log-probability without its log-std normaliser"}
  - {file: iql, find: "advantage = q - state.value.apply_fn(params, batch.obs)", replace: "advantage = state.value.apply_fn(params, batch.obs) - q", models: "advantage's sign flipped (V - Q)"}
  # --- ReBRAC ---
  - {file: rebrac, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: rebrac, find: "next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)", replace: "next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).max(0)", models: "max over the critics instead of the min"}
  - {file: rebrac, find: "next_q -= args.critic_bc_coef", replace: "next_q += args.critic_bc_coef", models: "critic behaviour cloning term's sign flipped"}
  - {file: rebrac, find: "((next_action - batch.next_action) ** 2)", replace: "((next_action - batch.action) ** 2)", models: "critic BC term against the current action instead of the next"}
  - {file: rebrac, find: "return (args.actor_bc_coef * ((action - batch.action) ** 2).sum(-1) - lmbda * q).mean()", replace: "return (-args.actor_bc_coef * ((action - batch.action) ** 2).sum(-1) - lmbda * q).mean()", models: "actor behaviour cloning term's sign flipped"}
  - {file: rebrac, find: "jax.lax.stop_gradient(1 / (jnp.abs(q).mean() + 1e-7)) if args.normalize_q else 1.0", replace: "1 / (jnp.abs(q).mean() + 1e-7) if args.normalize_q else 1.0", models: "stop-gradient removed from the Q normaliser"}
  - {file: rebrac, find: "q = state.critic.apply_fn(state.critic.params, batch.obs, action).min(0)", replace: "q = state.critic.apply_fn(state.critic.params, batch.obs, action).max(0)", models: "actor maximises the max over critics instead of the min"}
  - {file: rebrac, find: "x = nn.LayerNorm()(x)  # LayerNorm in the critic only", replace: "x = x  # LayerNorm in the critic only", models: "critic LayerNorm left out"}
  - {file: rebrac, find: "state.critic.params, state.critic_target, args.polyak_step", replace: "state.critic_target, state.critic_target, args.polyak_step", models: "target critics never updated"}
  - {file: rebrac, find: "next_action = state.actor.apply_fn(state.actor_target, batch.next_obs)", replace: "next_action = state.actor.apply_fn(state.actor.params, batch.next_obs)", models: "target actor not used"}
  # --- SAC-N ---
  - {file: sac_n, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: sac_n, find: "batch.next_obs, next_action).min(0)", replace: "batch.next_obs, next_action).max(0)", models: "max over the ensemble instead of the min"}
  - {file: sac_n, find: "next_q = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action)", replace: "next_q = state.critic.apply_fn(state.critic.params, batch.next_obs, next_action)", models: "target critics not used"}
  - {file: sac_n, find: "next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob", replace: "next_q += state.alpha.apply_fn(state.alpha.params) * next_log_prob", models: "entropy term's sign flipped in the target"}
  - {file: sac_n, find: "return (alpha * log_prob - q).mean(), log_prob.mean()", replace: "return (-alpha * log_prob - q).mean(), log_prob.mean()", models: "entropy term's sign flipped in the actor loss"}
  - {file: sac_n, find: "return -jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", replace: "return jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", models: "temperature loss's sign flipped"}
  - {file: sac_n, find: "log_prob -= (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)", replace: "log_prob -= 0.0", models: "tanh change of variables left out of the log-probability"}
  - {file: sac_n, find: "q = state.critic.apply_fn(state.critic.params, batch.obs, action).min(0)", replace: "q = state.critic.apply_fn(state.critic.params, batch.obs, action).mean(0)", models: "actor reads the ensemble mean instead of the min"}
  - {file: sac_n, find: "critic.params, state.critic_target, args.polyak_step", replace: "state.critic_target, state.critic_target, args.polyak_step", models: "target critics never updated"}
  - {file: sac_n, find: "state = update_alpha(state, jax.lax.stop_gradient(log_prob))", replace: "state = state", models: "temperature never updated"}
  # --- EDAC ---
  - {file: edac, find: "return ((q - target) ** 2).mean(1).sum() + args.eta * ensemble_diversity(grads)", replace: "return ((q - target) ** 2).mean(1).sum() - args.eta * ensemble_diversity(grads)", models: "diversity term's sign flipped (gradients aligned, not diversified)"}
  - {file: edac, find: "return ((sum_all - (g**2).sum((0, 2))) / (g.shape[0] - 1)).mean()", replace: "return (sum_all / (g.shape[0] - 1)).mean()", models: "diversity term counts each critic's gradient with itself (i = j pairs)"}
  - {file: edac, find: "g = grads / (jnp.linalg.norm(grads, axis=-1, keepdims=True) + 1e-6)", replace: "g = grads", models: "gradients not normalised (cosine similarity becomes a dot product)"}
  - {file: edac, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: edac, find: "next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob", replace: "next_q += state.alpha.apply_fn(state.alpha.params) * next_log_prob", models: "entropy term's sign flipped in the target"}
  - {file: edac, find: "batch.next_obs, next_action).min(0)", replace: "batch.next_obs, next_action).max(0)", models: "max over the ensemble instead of the min"}
  - {file: edac, find: "return q, pullback(jnp.ones_like(q))[0]", replace: "return q, jax.lax.stop_gradient(pullback(jnp.ones_like(q))[0])", models: "stop-gradient added to the diversity term's gradients (the term no longer trains)"}
  # --- CQL ---
  - {file: cql, find: "args.cql_min_q_weight * (lse - q[:, 0]).mean()", replace: "args.cql_min_q_weight * (q[:, 0] - lse).mean()", models: "conservative term's sign flipped (OOD Q pushed up, data Q down)"}
  - {file: cql, find: "uniform_density = jnp.full((n, batch_size), action_dim * jnp.log(0.5))", replace: "uniform_density = jnp.zeros((n, batch_size))", models: "density correction left out of CQL(H) (uniform samples)"}
  - {file: cql, find: "return jax.lax.stop_gradient(actions), jax.lax.stop_gradient(log_density)", replace: "return jax.lax.stop_gradient(actions), jnp.zeros_like(log_density)", models: "density correction left out of CQL(H) (all samples)"}
  - {file: cql, find: "return temperature * jax.nn.logsumexp((q_samples - log_density) / temperature, axis=1)", replace: "return temperature * jax.nn.logsumexp((q_samples - log_density) / temperature, axis=2)", models: "logsumexp over the batch instead of the action samples"}
  - {file: cql, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: cql, find: "next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob", replace: "next_q += state.alpha.apply_fn(state.alpha.params) * next_log_prob", models: "entropy term's sign flipped in the target"}
  - {file: cql, find: "batch.next_obs, next_action).min(0)", replace: "batch.next_obs, next_action).max(0)", models: "max over the ensemble instead of the min"}
  - {file: cql, find: "return (alpha * log_prob - q).mean(), log_prob.mean()", replace: "return (-alpha * log_prob - q).mean(), log_prob.mean()", models: "entropy term's sign flipped in the actor loss"}
  - {file: cql, find: "return -jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", replace: "return jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", models: "temperature loss's sign flipped"}
  - {file: cql, find: "log_prob -= (2 * (jnp.log(2.0) - pre_tanh - nn.softplus(-2 * pre_tanh))).sum(-1)", replace: "log_prob -= 0.0", models: "tanh change of variables left out of the log-probability"}
  - {file: cql, find: "TrainState.create(apply_fn=actor.apply, params=actor_params, tx=actor_adam)", replace: "TrainState.create(apply_fn=actor.apply, params=actor_params, tx=adam)", models: "actor trained at the critic's learning rate"}
  # --- DT ---
  - {file: dt, find: "jnp.tril(jnp.ones((n, n), bool))[None, None]", replace: "jnp.ones((n, n), bool)[None, None]", models: "causal mask removed (a step attends to later tokens)"}
  - {file: dt, find: "states = nn.LayerNorm()(x).reshape(batch, k, 3, self.embed_dim)[:, :, 1]", replace: "states = nn.LayerNorm()(x).reshape(batch, k, 3, self.embed_dim)[:, :, 2]", models: "action predicted from its own action token (a label leak)"}
  - {file: dt, find: "states = nn.LayerNorm()(x).reshape(batch, k, 3, self.embed_dim)[:, :, 1]", replace: "states = nn.LayerNorm()(x).reshape(batch, k, 3, self.embed_dim)[:, :, 0]", models: "action predicted from the return token instead of the state token"}
  - {file: dt, find: "& jnp.repeat(valid, 3, 1)[:, None, None, :n]", replace: "& jnp.ones_like(jnp.repeat(valid, 3, 1))[:, None, None, :n]", models: "padding attended to"}
  - {file: dt, find: "return (error * window.valid).sum() / window.valid.sum()", replace: "return error.mean()", models: "padded steps counted in the loss"}
  - {file: dt, find: "return jnp.where(b[1], b[0], a[0] + b[0]), a[1] | b[1]", replace: "return a[0] + b[0], a[1] | b[1]", models: "returns-to-go summed across episode boundaries"}
  - {file: dt, find: "end = jnp.minimum(start + context_len - 1, ends[start])", replace: "end = start + context_len - 1", models: "a window runs past its episode's end"}
  - {file: dt, find: "rtg = np.where(ended, target, ctx.rtg[:, -1] - reward * act.reward_scale)", replace: "rtg = np.where(ended, target, ctx.rtg[:, -1])", models: "return-to-go not decremented by the rewards received"}
  - {file: dt, find: "shift(ctx.valid & ~new_episode[:, None], np.ones(len(obs), bool)),", replace: "shift(ctx.valid, np.ones(len(obs), bool)),", models: "a new episode's context keeps the last episode's steps"}
  - {file: dt, find: "x = x + nn.Dropout(self.dropout)(h, deterministic)", replace: "x = nn.Dropout(self.dropout)(h, deterministic)", models: "attention's residual connection dropped"}
  # --- MOPO ---
  - {file: mopo, find: "reward = sample[:, -1] - penalty  # MOPO's penalised reward r - eta * u(s, a)", replace: "reward = sample[:, -1] + penalty  # MOPO's penalised reward r - eta * u(s, a)", models: "MOPO's penalty's sign flipped (uncertainty rewarded)"}
  - {file: mopo, find: "reward = sample[:, -1] - penalty  # MOPO's penalised reward r - eta * u(s, a)", replace: "reward = sample[:, -1]  # MOPO's penalised reward r - eta * u(s, a)", models: "MOPO's penalty left out"}
  - {file: mopo, find: "next_obs = obs + sample[:, :-1]", replace: "next_obs = sample[:, :-1]", models: "model's predicted change read as the next state"}
  - {file: mopo, find: "sample = mean[elite] + std[elite] * jax.random.normal(rng_noise, mean.shape[1:])", replace: "sample = mean[elite]", models: "model samples without its predicted noise (mean only)"}
  - {file: mopo, find: "on = kept & (~done | args.rollout_past_terminal)", replace: "on = kept", models: "a rollout goes on past a predicted terminal state"}
  - {file: mopo, find: "new = Transitions(obs, action, reward, next_obs, done.astype(jnp.float32), action, timestep)", replace: "new = Transitions(obs, action, reward, next_obs, jnp.zeros_like(reward), action, timestep)", models: "predicted terminals stored as not done (done mask dropped from model transitions)"}
  - {file: mopo, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: mopo, find: "next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob", replace: "next_q += state.alpha.apply_fn(state.alpha.params) * next_log_prob", models: "entropy term's sign flipped in the target"}
  - {file: mopo, find: "num_real = int(args.batch_size * args.real_ratio)", replace: "num_real = args.batch_size - int(args.batch_size * args.real_ratio)", models: "real_ratio read as the model's share"}
  - {file: mopo, find: "state.actor.step % args.rollout_interval == 0", replace: "state.actor.step % args.rollout_interval == 1", models: "first rollout only after rollout_interval updates (training starts on an empty buffer)"}
  # --- MOReL ---
  - {file: morel, find: "unknown = state.model.disagreement(mean) > threshold", replace: "unknown = state.model.disagreement(mean) < threshold", models: "MOReL's halting comparison reversed"}
  - {file: morel, find: "reward, done = jnp.where(unknown, halt_reward, sample[:, -1]), done | unknown", replace: "reward, done = jnp.where(unknown, halt_reward, sample[:, -1]), done", models: "an unknown transition does not halt its rollout"}
  - {file: morel, find: "halt_reward = state.model.min_reward + args.term_penalty_offset", replace: "halt_reward = state.model.min_reward - args.term_penalty_offset", models: "halting penalty's sign flipped (halting rewarded)"}
  - {file: morel, find: "threshold = args.threshold_coef * state.model.statistic(args.threshold_stat)", replace: "threshold = args.threshold_coef", models: "threshold not scaled by the dataset's disagreement"}
  - {file: dynamics, find: "delta = means if self.disagreement_reward else means[..., :-1]", replace: "delta = means", models: "disagreement includes the reward column"}
  - {file: morel, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  # --- COMBO ---
  - {file: combo, find: "penalty = args.cql_min_q_weight * (lse.mean() - q[:, :real].mean())", replace: "penalty = args.cql_min_q_weight * (lse.mean() + q[:, :real].mean())", models: "COMBO's data term pushes Q down instead of up"}
  - {file: combo, find: "penalty = args.cql_min_q_weight * (lse.mean() - q[:, :real].mean())", replace: "penalty = args.cql_min_q_weight * (q[:, :real].mean() - lse.mean())", models: "conservative term's sign flipped"}
  - {file: combo, find: "model = jax.tree.map(lambda x: x[real:], batch)", replace: "model = jax.tree.map(lambda x: x[:real], batch)", models: "Q pushed down at the dataset's states instead of the model's"}
  - {file: combo, find: "uniform_density = jnp.full((n, batch_size), action_dim * jnp.log(0.5))", replace: "uniform_density = jnp.zeros((n, batch_size))", models: "density correction left out of CQL(H) (uniform samples)"}
  - {file: combo, find: "reward = sample[:, -1]  # unpenalised: the critic is conservative instead", replace: "reward = sample[:, -1] - state.model.uncertainty(mean, std, 'max_std')  # unpenalised: the critic is conservative instead", models: "MOPO's penalty left in (COMBO is unpenalised)"}
  - {file: combo, find: "target = batch.reward + args.gamma * (1 - batch.done) * next_q", replace: "target = batch.reward + args.gamma * next_q", models: "done mask dropped from the bootstrapped target"}
  - {file: combo, find: "next_q -= state.alpha.apply_fn(state.alpha.params) * next_log_prob", replace: "next_q += state.alpha.apply_fn(state.alpha.params) * next_log_prob", models: "entropy term's sign flipped in the target"}
  # --- Unifloral ---
  - {file: unifloral, find: "target = batch.reward + h[\"gamma\"] * (1 - batch.done) * next_v", replace: "target = batch.reward + h[\"gamma\"] * next_v", models: "done mask dropped from the bootstrapped target"}
  - {file: unifloral, find: "next_v = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).min(0)", replace: "next_v = state.critic.apply_fn(state.critic_target, batch.next_obs, next_action).max(0)", models: "max over the ensemble instead of the min"}
  - {file: unifloral, find: "next_v = state.value.apply_fn(state.value.params, batch.next_obs)", replace: "next_v = state.value.apply_fn(state.value.params, batch.obs)", models: "value target at the current observation instead of the next"}
  - {file: unifloral, find: "if args.use_awr:", replace: "if not args.use_awr:", models: "AWR weight applied under the wrong condition"}
  - {file: unifloral, find: "actor_params = state.actor_target if args.target_actor else state.actor.params", replace: "actor_params = state.actor.params if args.target_actor else state.actor_target", models: "target_actor switch read inverted"}
  - {file: unifloral, find: " critic = state.critic_target if args.q_target_in_actor else state.critic.params", replace: " critic = state.critic.params if args.q_target_in_actor else state.critic_target", models: "q_target_in_actor switch read inverted"}
  - {file: unifloral, find: "return q.min(0) if args.aggregate_q == \"min\" else q.mean(0)", replace: "return q.mean(0) if args.aggregate_q == \"min\" else q.min(0)", models: "aggregate_q's min and mean swapped"}
  - {file: unifloral, find: "next_v -= h[\"critic_entropy_coef\"] * entropy_coef(state) * next_log_prob", replace: "next_v += h[\"critic_entropy_coef\"] * entropy_coef(state) * next_log_prob", models: "entropy term's sign flipped in the target"}
  - {file: unifloral, find: "loss += h[\"actor_entropy_coef\"] * alpha * log_prob", replace: "loss -= h[\"actor_entropy_coef\"] * alpha * log_prob", models: "entropy term's sign flipped in the actor loss"}
  - {file: unifloral, find: "return -jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", replace: "return jnp.log(state.alpha.apply_fn(params)) * (log_prob + target_entropy)", models: "temperature loss's sign flipped"}
  - {file: unifloral, find: "return jnp.tanh(x), gaussian_log_prob(x, mean, log_std) - tanh_correction(x)", replace: "return jnp.tanh(x), gaussian_log_prob(x, mean, log_std)", models: "tanh change of variables left out of the log-probability"}
  - {file: unifloral, find: "next_v -= h[\"critic_bc_coef\"] * ((next_action - batch.next_action) ** 2).sum(-1)", replace: "next_v += h[\"critic_bc_coef\"] * ((next_action - batch.next_action) ** 2).sum(-1)", models: "critic behaviour cloning term's sign flipped"}
  - {file: unifloral, find: "loss += h[\"actor_bc_coef\"] * weight * bc_distance(args, out, action, batch.action)", replace: "loss -= h[\"actor_bc_coef\"] * weight * bc_distance(args, out, action, batch.action)", models: "actor behaviour cloning term's sign flipped"}
  - {file: unifloral, find: "return jnp.abs(expectile - (diff < 0)) * diff**2", replace: "return jnp.abs(expectile - (diff > 0)) * diff**2", models: "expectile weight inverted"}
  - {file: unifloral, find: "return ((q - target) ** 2).mean(1).sum() + diversity", replace: "return ((q - target) ** 2).mean(1).sum() - diversity", models: "diversity term's sign flipped"}
  - {file: unifloral, find: "reward = sample[:, -1] - state.hyper[\"penalty_coef\"] * uncertainty  # MOPO's r - eta * u", replace: "reward = sample[:, -1] + state.hyper[\"penalty_coef\"] * uncertainty  # MOPO's r - eta * u", models: "MOPO's penalty's sign flipped"}
  - {file: unifloral, find: "jax.lax.stop_gradient(1 / (jnp.abs(q).mean() + 1e-7))", replace: "(1 / (jnp.abs(q).mean() + 1e-7))", models: "stop-gradient removed from the Q normaliser"}
  - {file: unifloral, find: "critic_target = optax.incremental_update(state.critic.params, state.critic_target, step)", replace: "critic_target = state.critic_target", models: "target critics never updated"}
  # --- dynamics (the world model) ---
  - {file: dynamics, find: "nll = (((mean - y) ** 2) * jnp.exp(-logvar) + logvar).mean((1, 2))", replace: "nll = (((mean - y) ** 2) * jnp.exp(-logvar)).mean((1, 2))", models: "Gaussian NLL without its log-variance term"}
  - {file: dynamics, find: "nll = (((mean - y) ** 2) * jnp.exp(-logvar) + logvar).mean((1, 2))", replace: "nll = (((mean - y) ** 2) * jnp.exp(logvar) + logvar).mean((1, 2))", models: "NLL multiplies by the variance instead of dividing"}
  - {file: dynamics, find: "bounds = (params[\"params\"][\"max_logvar\"] - params[\"params\"][\"min_logvar\"]).sum(-1)", replace: "bounds = (params[\"params\"][\"min_logvar\"] - params[\"params\"][\"max_logvar\"]).sum(-1)", models: "log-variance bound penalty's sign flipped"}
  - {file: dynamics, find: "return mean * self.out_std + self.out_mean, jnp.exp(0.5 * logvar) * self.out_std", replace: "return mean * self.out_std + self.out_mean, jnp.exp(logvar) * self.out_std", models: "variance used as the standard deviation"}
  - {file: dynamics, find: "return mean * self.out_std + self.out_mean, jnp.exp(0.5 * logvar) * self.out_std", replace: "return mean, jnp.exp(0.5 * logvar)", models: "predictions left in normalised units"}
  - {file: dynamics, find: "y = np.concatenate([data.next_obs - data.obs, data.reward[:, None]], 1)", replace: "y = np.concatenate([data.next_obs, data.reward[:, None]], 1)", models: "model trained on the next state, read as the change"}
  - {file: dynamics, find: "return jnp.linalg.norm(std, axis=-1).max(0)", replace: "return jnp.linalg.norm(std, axis=-1).min(0)", models: "MOPO's max-std uncertainty takes the min over elites"}
  - {file: dynamics, find: "return ~jnp.isfinite(next_obs).all(-1) | (jnp.abs(next_obs[..., 1]) > 0.2)", replace: "return ~jnp.isfinite(next_obs).all(-1) | (jnp.abs(next_obs[..., 1]) < 0.2)", models: "InvertedPendulum's termination reversed"}
  - {file: dynamics, find: "healthy = (z_lo < z) & (z < z_hi) & (a_lo < angle) & (angle < a_hi)", replace: "healthy = (z_lo < z) & (z < z_hi)", models: "Hopper/Walker's angle check left out (falls not terminal)"}
  - {file: dynamics, find: "better = ((best - error) / best > args.min_improvement)", replace: "better = ((error - best) / best > args.min_improvement)", models: "early stopping keeps the worse snapshot"}
  - {file: dynamics, find: "elites = np.sort(np.argsort(best)[: args.num_elites])", replace: "elites = np.sort(np.argsort(-best)[: args.num_elites])", models: "elites chosen by the largest holdout error"}
  - {file: dynamics, find: "return jnp.linalg.norm(delta[:, None] - delta[None, :], axis=-1).max((0, 1))", replace: "return jnp.linalg.norm(delta[:, None] - delta[None, :], axis=-1).mean((0, 1))", models: "MOReL's disagreement: mean pairwise distance instead of the largest"}

  # --- The package (unifloral_kit/) and the shared blocks (written into every method file) ---
  - {file: kit.data, find: "obs[:-1], action, ep.rewards, obs[1:], ep.terminations, next_action", replace: "obs[:-1], action, ep.rewards, obs[1:], ep.terminations | ep.truncations, next_action", models: "a time-limit truncation stored as a terminal (no bootstrap at the time limit)"}
  - {file: kit.data, find: "obs[:-1], action, ep.rewards, obs[1:], ep.terminations, next_action", replace: "obs[:-1], action, ep.rewards, obs[:-1], ep.terminations, next_action", models: "next observation is the current one (transitions misaligned by a step)"}
  - {file: kit.data, find: "next_action = np.concatenate([action[1:], action[-1:]])", replace: "next_action = np.concatenate([action[1:], action[:1]])", models: "an episode's last next_action wraps to its first action (across the episode boundary)"}
  - {file: kit.data, find: "action = np.clip(2 * (action - low) / (high - low) - 1, -1, 1)", replace: "action = np.clip(action, -1, 1)", models: "dataset actions not rescaled from the action space's bounds to [-1, 1]"}
  - {file: kit.data, find: "action = np.clip(2 * (action - low) / (high - low) - 1, -1, 1)", replace: "action = np.clip((action - low) / (high - low), -1, 1)", models: "actions rescaled to [0, 1] instead of [-1, 1]"}
  - {file: kit.data, find: "parts = [episodes_to_transitions(ds, space.low, space.high) for ds in datasets]", replace: "parts = [episodes_to_transitions(ds, space.low, space.high) for ds in datasets[:1]]", models: "a concatenated dataset (medium-expert) keeps only its first part"}
  - {file: kit.data, find: "return 100 * (np.asarray(returns) - lo) / (hi - lo)", replace: "return 100 * np.asarray(returns) / hi", models: "normalised score without the random policy's reference"}
  - {file: kit.data, find: "return np.concatenate([flatten_obs(obs[k]) for k in sorted(obs)], axis=-1)", replace: "return np.concatenate([flatten_obs(obs[k]) for k in obs], axis=-1)", models: "dict observations flattened in storage order, not the environment's sorted order"}
  - {file: kit.eval_envs, find: "ended = terminated | truncated", replace: "ended = terminated", models: "a time-limit truncation does not end the evaluation episode (returns summed across episodes)"}
  - {file: kit.eval_envs, find: "self.obs, _ = self.envs.reset(seed=[seed + i for i in range(n)])", replace: "self.obs, _ = self.envs.reset(seed=[seed for i in range(n)])", models: "every evaluation worker reset with the same seed (the same episode n times)"}
  - {file: kit.eval_envs, find: "env_action = self.low + (action + 1) * (self.high - self.low) / 2", replace: "env_action = action", models: "policy actions in [-1, 1] not rescaled to the environment's bounds"}
  - {file: kit.eval_envs, find: "self.running[i] = 0.0", replace: "self.running[i] = self.running[i]", models: "episodic return not reset between a worker's episodes"}
  - {file: kit.eval_envs, find: "self.quota = num_episodes // n + (np.arange(n) < num_episodes % n)", replace: "self.quota = num_episodes // n + (np.arange(n) <= num_episodes % n)", models: "one episode too many in the quotas (more than num_episodes returns)"}
  - {file: kit.eval_envs, find: "if terminated or truncated:", replace: "if truncated:", models: "a terminated environment not reset (steps past its end)"}
  - {file: kit.eval_envs, find: "action = np.clip(np.nan_to_num(np.asarray(action)), -1, 1)", replace: "action = np.asarray(action)", models: "actions not clipped to [-1, 1] before rescaling"}
  - {file: kit.bandit, find: "ucb = sums / pulls + np.sqrt(alpha * np.log(t + 1) / pulls)", replace: "ucb = sums / pulls - np.sqrt(alpha * np.log(t + 1) / pulls)", models: "UCB's confidence bonus subtracted (pessimism instead of optimism)"}
  - {file: kit.bandit, find: "ucb = sums / pulls + np.sqrt(alpha * np.log(t + 1) / pulls)", replace: "ucb = sums / pulls", models: "no confidence bonus (greedy after one round)"}
  - {file: kit.bandit, find: "best = np.argmax(empirical, axis=1)", replace: "best = np.argmax(pulls, axis=1)", models: "the most pulled arm reported instead of the empirically best"}
  - {file: kit.bandit, find: "pulled[:, t], reported[:, t] = policy, arms[rows, best]", replace: "pulled[:, t], reported[:, t] = policy, policy", models: "the last pulled arm reported"}
  - {file: kit.bandit, find: "empirical = np.where(pulls > 0, sums / np.maximum(pulls, 1), -np.inf)", replace: "empirical = sums / np.maximum(pulls, 1)", models: "an arm never pulled read as mean 0 (the released script's defect)"}
  - {file: kit.bandit, find: "curve[:, t] = true_means[reported[:, t]]", replace: "curve[:, t] = empirical[rows, best]", models: "the curve reports the empirical mean of the chosen arm, not its true mean"}
  - {file: kit.bandit, find: "episode = (rng.random(repeats) * counts[policy]).astype(int)", replace: "episode = (rng.random(repeats) * episodes.shape[1]).astype(int)", models: "a policy with fewer episodes pulls the zero padding"}
  - {file: kit.bandit, find: "true_means = np.array([row[:n].mean() for row, n in zip(episodes, counts)])", replace: "true_means = np.array([row.mean() for row, n in zip(episodes, counts)])", models: "true means averaged over the zero padding"}
  - {file: kit.records, find: "\"mean_return\": float(np.mean(returns)),", replace: "\"mean_return\": float(np.max(returns)),", models: "the record's mean return is its best episode"}
  - {file: kit.records, find: "\"returns\": np.asarray(returns),", replace: "\"returns\": np.asarray(returns)[:1],", models: "the record keeps one episode's return"}
  - {file: kit.aggregate, find: "return {m: np.stack([curves[m, d][:, pulls - 1] for d in datasets], axis=1) for m in methods}", replace: "return {m: np.stack([curves[m, d][:, pulls] for d in datasets], axis=1) for m in methods}", models: "scores read one pull late (off by one in the budget)"}
  - {file: kit.aggregate, find: "np.random.seed(seed)", replace: "np.random.seed(0)", models: "the aggregate's bootstrap ignores its seed"}
  - {file: kit.run, find: "first, histories, elapsed = meta[\"chunk\"] + 1, meta[\"history\"], meta[\"elapsed_s\"]", replace: "first, histories, elapsed = meta[\"chunk\"], meta[\"history\"], meta[\"elapsed_s\"]", models: "a resumed run repeats its last checkpointed chunk"}
  - {file: kit.run, find: "first, histories, elapsed = meta[\"chunk\"] + 1, meta[\"history\"], meta[\"elapsed_s\"]", replace: "first, histories, elapsed = meta[\"chunk\"] + 1, [[] for _ in runs], meta[\"elapsed_s\"]", models: "a resumed run loses the history before its checkpoint"}
  - {file: kit.run, find: "state, meta = load_checkpoint(path, run_id, same, state)", replace: "_, meta = load_checkpoint(path, run_id, same, state)", models: "a resumed run restarts from fresh networks"}
  - {file: kit.run, find: "rngs = jax.vmap(jax.random.fold_in, (0, None))(rng_train, chunk)", replace: "rngs = jax.vmap(jax.random.fold_in, (0, None))(rng_train, 0)", models: "every chunk trained with the same keys"}
  - {file: kit.run, find: "module.evaluation_seed(a.seed),", replace: "module.evaluation_seed(a.seed, num_chunks),", models: "the final evaluation reuses the last chunk's evaluation seed"}
  - {file: shared.evaluation, find: "obs = (episodes.obs - policy[\"obs_mean\"]) / policy[\"obs_std\"]", replace: "obs = episodes.obs", models: "evaluation observations not normalised as in training"}
  - {file: shared.evaluation, find: "episodes.step(act(policy[\"actor\"], obs, keys[episodes.t % 1024]))", replace: "episodes.step(act(policy[\"actor\"], obs, keys[0]))", models: "one key for every evaluation step (the same action noise each step)"}
  - {file: shared.training_loop, find: "data = data._replace(obs=(data.obs - mean) / std, next_obs=(data.next_obs - mean) / std)", replace: "data = data._replace(obs=(data.obs - mean) / std)", models: "next observations not normalised (targets computed at raw next states)"}
  - {file: shared.training_loop, find: "std = data.obs.std(0) + 1e-3 if normalize_obs else np.ones(dim, np.float32)", replace: "std = data.obs.std(0) + 1e-3 if normalize_obs else np.zeros(dim, np.float32)", models: "unnormalised runs divide by a zero std"}
  - {file: shared.training_loop, find: "return seed * 100_003 + chunk", replace: "return seed * 100_003", models: "every evaluation of a run uses the same seed"}
  - {file: shared.training_loop, find: "policy[\"actor\"] = state.actor.params", replace: "policy[\"actor\"] = policy[\"actor\"]", models: "evaluations and the record keep the initial policy"}
  - {file: shared.training_loop, find: "diverged = (chunk - 1) * args.eval_interval + bad + 1", replace: "diverged = chunk * args.eval_interval + bad + 1", models: "the divergence update counted a chunk late"}

# Survivors that cannot change any output, with the reason: file ("*": any), text on the original
# line, and optionally the operator (a substring of its name) and text on the mutated line.
equivalent:
  - {file: "*", line: "jnp.zeros((1, obs_dim))", operator: NumberReplacer, reason: "the batch size of the dummy input flax initialises with: parameters depend on shapes after the batch axis only"}
  - {file: "*", line: "jnp.abs(q).mean() + 1e-7", operator: Add_Sub, reason: "changes lambda by a relative 2e-7 / mean|Q| (under 1e-6 once mean|Q| > 0.2): no float32 tolerance can see it; the term only guards a division by zero"}
  - {file: "*", line: ".squeeze(-1)", operator: USub_UAdd, reason: "the output is (batch, 1): squeezing axis 1 is squeezing axis -1"}
  - {file: "*", line: "jnp.concatenate([obs, action], -1)", operator: USub_UAdd, reason: "the critic's inputs are (batch, features): axis 1 is axis -1"}
  - {file: td3_bc, line: "q = Ensemble(args.hidden_dims, num=1).apply(first_critic, batch.obs, action)[0]", operator: NumberReplacer, reason: "JAX clamps an out-of-range index: q[1] of a one-critic ensemble is q[0]"}
  - {file: iql, line: "log_prob = (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)", operator: USub_UAdd, mutated: ".sum(+1)", reason: "the terms are (batch, |A|): summing axis 1 is summing axis -1"}
  - {file: unifloral, line: "return (-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)", operator: USub_UAdd, mutated: ".sum(+1)", reason: "every caller passes (batch, |A|) actions (the batch, the rollout states' policy, the dataset action): summing axis 1 is summing axis -1"}
  - {file: rebrac, line: "** 2).sum(", operator: USub_UAdd, mutated: ".sum(+1)", reason: "the squared action errors are (batch, |A|): summing axis 1 is summing axis -1"}
  - {file: rebrac, line: "-1", operator: USub_UAdd, mutated: "+1", reason: "the axis of the critic BC term's .sum(-1) over (batch, |A|) errors: axis 1 is axis -1"}
  # --- The package ---
  - {file: kit.data, line: "for k in sorted(obs)], axis=-1)", operator: USub_UAdd, reason: "the flattened parts are (batch, dim): axis 1 is axis -1"}
  - {file: kit.data, line: "REPO = Path(__file__).resolve().parents[1]", operator: NumberReplacer, reason: "only the local builder's working directory: it runs as `python -m` of the installed package, which any working directory imports"}
  - {file: kit.data, line: "socket.create_connection((\"huggingface.co\", 443), timeout=5)", operator: NumberReplacer, reason: "untestable offline: with no network every port and timeout fails the same way, and the tests must not need a network"}
  - {file: kit.eval_envs, line: "return np.asarray(obs, np.float32).reshape(-1)", operator: NumberReplacer, reason: "NumPy reads any negative size as the one it infers"}
  - {file: kit.eval_envs, line: "os.cpu_count() or 1", operator: NumberReplacer, reason: "only the number of threads or environment groups: the copies are independent, so the grouping never changes a number"}
  - {file: kit.eval_envs, line: "self.process.join(timeout=10)", operator: NumberReplacer, reason: "how long a closing environment server is waited for; it answers at once"}
  - {file: kit.eval_envs, line: "bounds = np.linspace(0, n, min(n, os.cpu_count() or 1) + 1).astype(int)", operator: NumberReplacer, reason: "only how many groups the copies are split into: the copies are independent, so the grouping never changes a number"}
  - {file: kit.data, line: "return np.asarray(obs, np.float32).reshape(len(obs), -1)", operator: NumberReplacer, reason: "NumPy reads any negative size as the one it infers"}
  - {file: kit.data, line: "action = np.asarray(ep.actions, np.float32).reshape(n, -1)", operator: NumberReplacer, reason: "NumPy reads any negative size as the one it infers"}
  - {file: kit.eval_envs, line: "action = np.clip(np.nan_to_num(np.asarray(action)), -1, 1)", operator: NumberReplacer, reason: "every environment evaluated here clamps its controls to its bounds (MuJoCo's ctrlrange, Pendulum's torque limit), so an action past the box steps as its edge either way"}
  - {file: kit.eval_envs, line: "disable_env_checker=True, order_enforce=False", reason: "the checker and order-enforcing wrappers only check their caller (a warning at most): the same steps"}
  - {file: kit.eval_envs, line: "daemon=True)", operator: TrueWithFalse, reason: "the servers are stopped at exit by stop_idle; daemon only decides who ends one that is left"}
  - {file: kit.eval_envs, line: "os.cpu_count() or 1", operator: OrWithAnd, reason: "only the number of threads or environment groups: the copies are independent, so the grouping never changes a number"}
  - {file: kit.eval_envs, line: "for group", operator: ZeroIterationForLoop, reason: "only how environment servers end when the process exits (they are daemons and end with it)"}
  - {file: kit.eval_envs, line: "for groups in IDLE.values():", operator: ZeroIterationForLoop, reason: "only how environment servers end when the process exits (they are daemons and end with it)"}
  - {file: kit.eval_envs, line: "@atexit.register", operator: RemoveDecorator, reason: "only how environment servers end when the process exits (they are daemons and end with it)"}
  - {file: kit.records, line: "warnings.warn(f\"skipping {e}\", stacklevel=2)", operator: NumberReplacer, reason: "only the source line a warning names"}
  - {file: kit.records, line: "uuid.uuid4().hex[:8]", operator: NumberReplacer, reason: "one more random character in a run id"}
  - {file: shared.evaluation, line: "keys = np.asarray(jax.random.split(jax.random.fold_in(rng, episodes.t), 1024))", operator: NumberReplacer, reason: "JAX's partitionable threefry (its default) gives key i of a split the same whatever the split's size, so the 1024 keys used are the same"}
  - {file: shared.training_loop, line: "@jax.jit", operator: RemoveDecorator, reason: "only whether the chunk is compiled as one program: the same operations run op by op (slower)"}
  - {file: kit.run, line: "flush=True,", operator: TrueWithFalse, reason: "only when a printed line leaves the process's buffer, not what it says"}
  - {file: kit.run, line: "if backend == \"auto\":", reason: "only which evaluation backend steps the environments: sync and async give the same returns (tests/test_eval_envs.py)"}
  - {file: kit.run, line: "many = (os.cpu_count() or 1) > 2 and num_episodes >= 100", reason: "only which evaluation backend steps the environments: sync and async give the same returns (tests/test_eval_envs.py)"}
  - {file: kit.run, line: "stacked = [jnp.stack(x) if b else x[0] for b, x in zip(self.batched, leaves)]", operator: NumberReplacer, reason: "the unbatched leaves are the optimisers' step counters, 0 in every fresh policy: x[1] is x[0]"}
  - {file: shared.training_loop, line: "finite = np.all([np.isfinite(v).reshape(len(v), -1).all(1) for v in metrics.values()], 0)", operator: NumberReplacer, reason: "NumPy reads any negative size as the one it infers"}
  - {file: kit.bandit, line: "columns = [(d, p) for d in datasets for p in pulls if p <= len(rows_by_dataset[d][0][1])]", operator: NumberReplacer, mutated: "[0][ 2]", reason: "entry 2 of a curve's row is its lower bound, as long as its mean (entry 1)"}
  - {file: edac, line: "sum_all = (g.sum(0) ** 2).sum(-1)", operator: USub_UAdd, reason: "the summed gradients are (batch, |A|): summing axis 1 is summing axis -1"}
  - {file: edac, line: "obs = jnp.broadcast_to(obs, (*action.shape[:-1], obs.shape[-1]))", operator: USub_UAdd, mutated: "obs.shape[+1]", reason: "observations are (batch, obs_dim): shape[1] is shape[-1]"}
  - {file: sac_n, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: edac, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: cql, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: mopo, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: morel, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: combo, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: unifloral, line: "num: int = 2", operator: NumberReplacer, reason: "the ensemble's default size is never used: every construction passes num"}
  - {file: cql, line: "q_next = state.critic.apply_fn(params, batch.next_obs, samples[2])", operator: NumberReplacer, mutated: "samples[ 3]", reason: "samples holds three draws: JAX clamps index 3 to the last, samples[2]"}
  - {file: "*", line: "return (next_obs, timestep + 1, on), (new, kept, alive & ~finite)", reason: "a model row's timestep only fills its Transitions field: no model-based file reads it"}
  - {file: "*", line: "carry = data.obs[start], data.timestep[start], jnp.ones(args.rollout_batch_size, bool)", mutated: "data.timestep", reason: "a model row's timestep only fills its Transitions field: no model-based file reads it"}
  - {file: dt, line: "x, mask = x[:, -1:], mask[..., -1:, :]", reason: "only the last token's output is read from the last block: keeping more tokens beside it (each under the last mask row) is extra work, the same last output"}
  - {file: dt, line: "valid.reshape(*valid.shape, *[1] * (x.ndim - 1)), x[jnp.where(valid, idx, 0)], 0", operator: NumberReplacer, mutated: "idx, 1)", reason: "a padding position is zeroed whichever row it reads"}
  - {file: "*", line: "obs = jnp.broadcast_to(obs, (*action.shape[:-1], obs.shape[-1]))", operator: USub_UAdd, mutated: "obs.shape[+1]", reason: "every critic call passes (batch, obs_dim) observations: shape[1] is shape[-1]"}
  - {file: "*", line: "finite = jnp.isfinite(next_obs).all(-1) & jnp.isfinite(reward)", operator: USub_UAdd, mutated: "all(+1)", reason: "a model step's next observations are (batch, obs_dim): axis 1 is axis -1"}
  - {file: dynamics, line: "return ~(jnp.isfinite(next_obs).all(-1) & (z_lo <= z) & (z <= z_hi))", operator: USub_UAdd, mutated: "all(+1)", reason: "the rule reads (batch, obs_dim) next observations: axis 1 is axis -1"}
  - {file: dynamics, line: "def keep_better(better, new, old, shared: bool = False):", operator: FalseWithTrue, reason: "the default is never used: the one call passes shared"}
  - {file: combo, line: "q_next = state.critic.apply_fn(params, batch.next_obs, samples[2])", operator: NumberReplacer, mutated: "samples[ 3]", reason: "samples holds three draws: JAX clamps index 3 to the last, samples[2]"}

# step-viability parameters. Every stage reads its section through step_viability.config,
# which rejects unknown keys and bad values before any work starts.

psv:
  intervals_per_step: 12        # Hermite-Simpson collocation intervals per step
  step_duration: [0.225, 0.45]  # bounds on each step's free duration [s]: the five-link robot's shortest step, calibrated (docs/calibration.md)
  min_step_length: 0.02         # touchdown: swing foot at least this far ahead of the stance foot [m]
  max_step_length: 0.38         # ... and at most this far: 2*sqrt(L^2 - min_com_height^2); l_max of the filter [m]
  max_angular_velocity: 20.0    # bound on every link's angular velocity along both steps [rad/s]
  min_com_height: 0.231         # CoM height floor along both steps and of the CoM filter: 0.74 x 1.04 x (l1 + l2) [m]
  swing_clearance: 0.0          # swing-foot height lower bound at interior nodes [m]
  trunk_range: [-0.7853982, 0.7853982]  # trunk angle Q3 within 45 deg of upright along both steps [rad] (docs/calibration.md)
  friction_coefficient: 1.0     # |Fx| <= mu * Fy at the stance foot and at impact; null disables
  acceleration_weight: 0.1      # weight of the acceleration regulariser in the cost (see docs/psv.md)
  margin_reference: S2          # margin = |d_cp(S3)| - |d_cp(<this>)|
  margin_tolerance: 0.001       # the NLP asks for margin <= -margin_tolerance [m]
  margin_penalty: 100.0         # weight of the elastic slack on the margin constraint
  violation_penalty: 1000.0     # weight of step 2's fall slack, which relaxes its posture and contact limits
  step1_violation_penalty: 1.0e+5  # weight of step 1's fall slack (the two-phase search orders them anyway: docs/psv.md)
  stored_step: psv_plan         # the stored step: psv_plan (the PSV's own plan, step 1 executable when one exists) or label_blind (docs/psv.md)
  planner_capture_weight: 0.0   # label_blind only: weight of d_cp(S2)^2 in the planner's objective [1/m^2]
  violation_tolerance: 1.0e-4   # a certificate meets every row with the slacks at zero within constraint_tolerance + this (slack units)
  initial_guess_fractions: [0.5, 0.0, 0.3]  # starts, tried in order until a certificate: T = T_min + f (T_max - T_min)
  elastic_restart: true         # when no start converged: the first start again, slacks raised to make it elastic-feasible
  warm_start_library: 200       # the first start is the nearest certified plan of a library drawn from this many pool states; null: cold (docs/psv.md)
  warm_start_max_iter: 300      # IPOPT's iteration limit for a state's certified-plan first start (every other attempt keeps max_iter); null: max_iter
  max_resimulation_error: 0.05  # a certificate's plan re-simulates open loop within this [rad]
  refinement_intervals: [24, 36]  # finer meshes for plans the coarse mesh does not resolve (see docs/psv.md)
  max_iter: 400
  tol: 1.0e-3
  constraint_tolerance: 1.0e-4
  mu_strategy: adaptive

# Features of each step's series (docs/features.md). Every feature of a family is computed on
# every series: 7 features x 4 series = 28 columns per paper family, named <series>__<label>.
# A family is a list of {name, params}; params left out take the defaults of docs/features.md.
# A new family is a new key under `families`: every per-family stage of dvc.yaml (featurize,
# train, importance, ablate, tune) runs one branch per key; `initial` is the baseline's name.
features:
  series:
    - Q3
    - CoM_y
    - PSW_x
    - PSW_y
  families:
    statistical:
      - name: mean
      - name: variance
      - name: skewness
        params: {bias_corrected: false}           # eq. 3 (population g1)
      - name: kurtosis
        params: {excess: true, bias_corrected: false}   # eq. 4 minus 3: 0 for a Gaussian, as the text says
      - name: minimum
      - name: maximum
      - name: quantile
        params: {q: 0.1, method: higher}          # eq. 7: an order statistic, no interpolation
    temporal:
      - name: length
      - name: peaks
        params: {support: 2}
      - name: mean_crossings
        params: {ties: strict}                    # eq. 9: a sample equal to the mean is no crossing
      - name: longest_run_above_mean
      - name: longest_run_below_mean
      - name: mean_abs_change
      - name: autocorr_mean
        params: {max_lag: 40}                     # L of eq. 13 (lags 0..40 ms)
    advanced:
      - name: tra
        params: {lag: 1}
      - name: tra
        params: {lag: 5}
      - name: c3
        params: {lag: 1}
      - name: c3
        params: {lag: 5}
      - name: corr_dim
        params: {emb_dim: 2, lag: 1, radii: {min: 0.1, max: 0.5, factor: 1.03}}   # radii x sample std
      - name: hurst_rs
        params: {windows: {min: 8, max_fraction: 0.25, factor: 1.2}, corrected: false, unbiased: false}
      - name: dfa
        params: {windows: {min: 4, max_fraction: 0.1, factor: 1.2}, order: 1, overlap: false}

# Dask executor (docs/compute.md). scheduler_address (or DASK_SCHEDULER_ADDRESS) selects an
# existing cluster; otherwise a LocalCluster of n_workers single-threaded processes is used.
compute:
  n_workers: 2
  scheduler_address: null
  retries: 2
  shard_size: 32

# Dataset of section 2.3 (docs/dataset.md): grid, filters, where to label, coverage cells, seed.
dataset:
  grid:
    angle_step: 0.3140            # position lattice [rad] (paper)
    speed_step: 3.0               # velocity lattice [rad/s] (paper)
    max_speed: 15.0               # unpublished: 15 gives a pool of 91,502 (12 gives 49,597; paper 74,618)
  filters:
    # CoM height > psv.min_com_height; d_N uses psv.max_step_length and capture_step_time
    min_com_vertical_velocity: -0.6          # [m/s]
    max_capture_steps: 3          # N-step capturability, N <= 3
    capture_step_time: 0.15       # [s] dt_min of the point-mass capturability filter, shorter than the robot's (docs/calibration.md); null: psv.step_duration[0]
  label_sampling:                 # where a subset (the profile's n_label set) is drawn: docs/dataset.md
    method: uniform               # uniform: the sample's stable fraction estimates the pool's; border: the band below
    variable: S1_dCoM_y           # CoM vertical velocity of S1 [m/s]: the border of the -0.6 filter
    value_range: [-0.6, -0.2]     # border method only (and the report's bins)
    bins: 2                       # equal shares over [-0.6, -0.4] and [-0.4, -0.2]
    stop_at_n_per_class: true     # uniform: label the draw in order, stop once both classes have n_per_class (n_label caps it)
  balance:
    unstable_causes: [step2, capture_point]   # the unstable labels the balanced table holds; step1 falls show in their series (docs/dataset.md)
  coverage_bins: 2                # equal-width bins per state variable: 2^10 coverage cells
  seed: 0

# Scale of a run: switch with `profile: paper` or `dvc exp run -S profile=paper`.
# n_label: pool conditions to label (null = the whole pool); n_per_class: balanced steps per class.
profiles:
  tiny:                           # a smoke run of the whole pipeline (5-fold CV needs >= 5 per class)
    n_label: 60
    n_per_class: 10
    n_holdout: 8                  # labelled held-out continuous states (docs/holdout.md)
    unstable_causes: [step1, step2, capture_point]   # a smoke run balances every cause (its models are no benchmark)
    n_library: 20                 # warm-start library states (null: psv.warm_start_library)
    tuning_trials: 12             # replaces tuning.n_trials: 10 start-up and 2 TPE trials (a smoke test of both)
    reports: reports/tiny         # git-ignored: a smoke run leaves the committed reports/ alone
  quick:                          # the default: the whole dvc repro in about 1.5 h on 2 cores (docs/dataset.md)
    n_label: 1200                 # at most: stops once 250 stable and 250 step2/capture_point labels are in; ~115 step2 in 1,200 (docs/dataset.md)
    n_per_class: 250
    n_holdout: 200                # labelled held-out continuous states (docs/holdout.md)
  paper:                          # section 2.3: 4000 + 4000 from a uniform sample of the pool
    n_label: 2600                 # at most: what 1 h 30 min of the label stage buys at the quick labels' 4.13 s per label on 2 workers (label_budget_size; label_sample_size would ask 53,200), docs/dataset.md
    n_per_class: 4000
    n_holdout: 1000               # labelled held-out continuous states (docs/holdout.md)
    reports: reports/paper        # its results, beside the quick profile's reports/
profile: quick
reports: reports                  # the active profile's results directory (dvc.yaml paths)

# Modeling (docs/modeling.md; schema step_viability.modeling.params). Paper-like defaults: a
# 100-tree forest, stratified K = 5; tuning kept short so the quick profile runs in minutes.
model:
  n_estimators: 100
  max_depth: null               # grow to purity
  min_samples_leaf: 1
  max_features: sqrt
  class_weight: null
  criterion: gini
  random_state: 0
cv:
  n_splits: 5
  seed: 0
  groups: none                  # none | posture | block: grid states a fold keeps together (docs/holdout.md)
  block_size: 2                 # lattice steps a side of a block (groups: block)
metrics:
  threshold: 0.5                # predicted stable iff p_stable > threshold
importance:
  permutation_scoring: roc_auc
  permutation_repeats: 5
  shap_sample_size: 400         # held-out rows explained by SHAP; null = all
  seed: 0
  top_k: 10                     # paper Figure 5
ablation:
  k: 5                          # top-k features and PCA components (Table 3)
  methods:
    - mdi
    - extra_trees
    - permutation
    - shap
  selection: nested             # nested (honest) | full_data (the paper's, optimistic)
tuning:
  n_trials: 40                  # per study (all three tune stages within 20 min on paper; a profile's tuning_trials replaces it); 0 skips
  n_startup_trials: 10          # random trials before TPE (and the pruner) starts; n_trials must exceed it
  search_trees: 50              # trees of a trial's forest (the tuned forest has model.n_estimators)
  pruning: true                 # median pruner after each inner fold
  inner_splits: 3
  scoring: roc_auc
  seed: 0                       # with the family's name, each family's TPE seed (docs/modeling.md)
  bootstrap: 2000               # replicates of the interval of the gain over the default forest
  search_space:                 # n_estimators is not searched (search_trees: null and a range to search it)
    max_depth: [2, 32]
    min_samples_leaf: [1, 20]
    max_features: [0.1, 1.0]
    class_weight: [null, balanced]

# The held-out set of continuous states (docs/holdout.md; its size is the profile's
# n_holdout, its draw seeded by dataset.seed) and the grouped against random CV: how they are
# scored.
holdout:
  bootstrap: 2000               # replicates of every bootstrap 95% interval
  seed: 0                       # seeds the bootstrap and the class-balanced resample

# The champion, picked and registered by the register stage (docs/serving.md; schema
# step_viability.serving.params): which trained forest is served, its operating point, what the
# served model accepts and where it is registered.
champion:
  rule: best_top_k              # best_top_k | best_overall | latency_budget
  latency_budget_ms: 0.5        # single-step p99 bound of rule latency_budget [ms]
  roc_auc_tie: 0.0              # candidates this close to the best ROC AUC are tied
  target_specificity: 0.95      # threshold: the lowest with out-of-fold specificity >= this
  min_samples: 225              # shortest planned step accepted (psv.step_duration min at 1 kHz)
  envelope_margin: 0.05         # in the domain: every feature within its training [min, max] widened by this fraction of max - min at each end (docs/serving.md)
  fall_rule: true               # answer a step whose Q3 / CoM_y cross psv.trunk_range / min_com_height by more than any stable step of data/steps.parquet as unstable, naming the bound (docs/serving.md)
  model_name: step-viability
  alias: champion
  latency_calls: 2000           # single-step calls of the latency profile
  latency_batch: 256            # steps per call for the batch throughput
  latency_seed: 0

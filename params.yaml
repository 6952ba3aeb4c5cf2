# step-viability parameters. Every stage reads its section through step_viability.config,
# which rejects unknown keys and bad values before any work starts.

psv:
  intervals_per_step: 12        # Hermite-Simpson collocation intervals per step
  step_duration: [0.15, 0.45]   # bounds on each step's free duration [s]
  min_step_length: 0.02         # touchdown: swing foot at least this far ahead of the stance foot [m]
  max_step_length: 0.38         # ... and at most this far: 2*sqrt(L^2 - min_com_height^2) [m]
  max_angular_velocity: 20.0    # bound on every link's angular velocity along both steps [rad/s]
  min_com_height: 0.231         # CoM height floor along both steps [m]
  swing_clearance: 0.0          # swing-foot height lower bound at interior nodes [m]
  trunk_range: [-1.5707963, 0.7853982]  # bounds on the trunk angle Q3 along both steps [rad]
  friction_coefficient: 1.0     # |Fx| <= mu * Fy at the stance foot and at impact; null disables
  acceleration_weight: 0.1      # weight of the acceleration regulariser in the cost (see docs/psv.md)
  margin_reference: S2          # margin = |d_cp(S3)| - |d_cp(<this>)|
  margin_tolerance: 0.001       # the NLP asks for margin <= -margin_tolerance [m]
  margin_penalty: 100.0         # weight of the elastic slack on the margin constraint
  violation_penalty: 1000.0     # weight of the fall slack that relaxes posture and contact limits
  violation_tolerance: 1.0e-4   # largest fall slack a stable plan may have
  initial_guess_durations: [0.3, 0.2, 0.4]  # one solver attempt per guess [s]
  restart_when_unstable: false  # keep trying guesses after a converged unstable attempt
  max_iter: 400
  tol: 1.0e-3
  constraint_tolerance: 1.0e-4
  mu_strategy: adaptive

# Features of each step's series (docs/features.md). Every feature of a family is computed on
# every series: 7 features x 4 series = 28 columns per paper family, named <series>__<label>.
# A family is a list of {name, params}; params left out take the defaults of docs/features.md.
# A new family is a new key under `families`: dvc.yaml's featurize stage runs one branch per key.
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

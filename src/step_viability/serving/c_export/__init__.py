"""Embedded C export of a :class:`~step_viability.serving.classifier.StepClassifier`.

:func:`~step_viability.serving.c_export.sources.c_sources` (and ``write_c_sources``) turns a
served classifier into self-contained C99 for the robot's controller:

* ``<name>.h``: the API. ``sv_answer_work(series, n, work, &answer)`` answers for one step as
  :meth:`StepClassifier.answer` does: the domain first (``serving.domain``: the physical bounds
  on the samples, then the training envelope of the features; ``answer.in_domain`` 0 and
  ``answer.bound``, ``answer.value`` name the first bound broken, ``p_stable`` 0), then

      p_stable = (1/T) Σ_t v_t(leaf_t(x)),   x_c = feature_c(series[s_c][0..n))

  where ``leaf_t`` goes left iff ``(double)(float)x[feature] <= threshold`` (scikit-learn's
  float32 cast, the comparison promoted to double as numpy/numba do); it returns
  ``answer.stable``, 1 only in the domain with ``p_stable > threshold``. Undefined
  (``in_domain`` -1, ``p_stable`` NaN) when ``n < min_samples``, a series the step needs is
  NULL or has a non-finite sample, or a feature is undefined (a constant series, say): the
  cases the Python classifier refuses. ``sv_p_stable`` is that ``p_stable``; ``sv_is_stable``
  is 1 (stable), 0 (not, or out of the domain) or -1 (undefined).
* ``<name>.c``: one function per distinct (feature, parameters) the classifier uses, parameters
  baked in as constants, the runtime helpers they call, the domain's bounds and the forest as
  ``static const`` arrays.
* ``harness.c``: a ``main`` reading steps from stdin and printing one line per step (formats:
  ``c_export.harness``).
* ``Makefile``: ``cc`` with ``harness.COMPILE_FLAGS`` and ``CFLAGS = harness.DEFAULT_CFLAGS``.

Modules: ``sources`` (the header, the source and its arrays; ``c_sources``), ``emitters`` (the C
of every registry feature, keyed by its registry name), ``helpers`` (the C runtime,
``runtime/*.c`` shipped as package data, and which helper needs which), ``harness`` (the
harness, the Makefile, the compiler flags; compiling and running the harness), ``text`` (C
literals, arrays, templates, the banner).

Fidelity: the C code follows the numba/numpy implementations operation by operation (numpy's
pairwise summation for ``mean``/``variance``/``std``, the same loop order elsewhere, the same
``floor(min·factor^i)`` window sizes with ``pow`` and ``log``, the same squared-radius
thresholds and pair counts for ``corr_dim``), so most features agree bit for bit; those numba
compiles with ``fastmath={"reassoc", "contract"}`` (``mean_abs_change``, ``autocorr_mean``,
``hurst_rs``, ``dfa``) and numpy's ``m₂**1.5`` (SIMD ``pow``) agree to rounding (~1e-15
relative). DFA's orthonormal detrending bases and the Anis–Lloyd–Peters ``log E[R/S]_n`` are
baked in as tables, computed by the Python code itself, for every window size a series of up to
``table_samples`` samples can use; longer series compute them at run time (a Stieltjes
orthonormalisation and C's ``lgamma``), which agrees to rounding. Do not compile with
``-ffast-math``: the generated code refuses to.
"""

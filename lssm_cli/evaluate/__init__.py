"""Evaluating trained latent models and policies. Models: open-loop prediction error against a static baseline
(thesis Table 2.1), filter reconstruction error, calibration of the predictive spread, and
prediction plots in the style of thesis figures 2.9 and 3.8.

``model_eval.evaluate_model`` computes the metrics, ``model_eval.prediction_examples`` the
data for plots, ``plots.plot_predictions`` draws them; ``kalman`` holds the exact filter and
predictor of a known linear-Gaussian system, the reference the tests compare models to.
``probes`` reads recorded hidden quantities out of a model's filtered state (latent
probes, figure 2.10), ``probe_plots`` draws them. ``adaptation`` measures the prediction error
around an unannounced physics change and the steps to recover (figure 2.9), ``adaptation_plots`` draws it. ``protocols`` scores the policy evaluation protocols (Table 3.6, fly-to-marker) that
``lssm_cli.run`` runs in an env; ``policy_plots`` draws them.
"""

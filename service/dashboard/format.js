/* Figures written for a person: significant figures, units, and "—" where a figure is missing,
   with a title that says why. No dependencies; loaded before charts.js and app.js. */
"use strict";

const Format = (() => {
  const MISSING = "—";
  const finite = v => typeof v === "number" && Number.isFinite(v);

  /* v to `digits` significant figures: 0.123456789 -> 0.123, 1234.56 -> 1235, 1.5e-7 -> 1.50e-7. */
  function sig(v, digits = 3) {
    if (!finite(v)) return MISSING;
    if (v === 0) return "0";
    const e = Math.floor(Math.log10(Math.abs(v)));
    if (e < -3 || e >= 6) {
      const [m, p] = v.toExponential(digits - 1).split("e");
      return `${m}e${Number(p)}`;
    }
    return v.toFixed(Math.max(0, digits - 1 - e));
  }

  /* A tick label: significant figures without trailing zeros (0.5, 2, 1e-4). */
  function tick(v) {
    const text = sig(v, 3);
    if (text.includes("e")) {
      const [m, p] = text.split("e");
      return `${m.replace(/\.?0+$/, "")}e${p}`;
    }
    return text.includes(".") ? text.replace(/\.?0+$/, "") : text;
  }

  const pct = (v, decimals = 1) => (finite(v) ? `${(v * 100).toFixed(decimals)}%` : MISSING);

  /* A length in metres, written with its unit: millimetres below a metre. */
  const length = m => (!finite(m) ? MISSING : Math.abs(m) < 1 ? `${sig(m * 1000)} mm` : `${sig(m)} m`);

  const WHY = {
    linear_probe_accuracy: "no linear probe: it needs two or more categories with two or more held-out objects each",
    grasp_balanced_accuracy: "every validation grasp had the same outcome: balanced accuracy needs successes and failures",
    grasp_auc: "every validation grasp had the same outcome: AUC needs successes and failures",
    seeds: "a baseline: nothing was trained, so there are no seeds",
  };
  const why = key => WHY[key] || `${String(key).replace(/_/g, " ")}: not computed for this model`;

  const NAMES = {
    grasp_n: "validation grasps", grasp_success_rate: "grasps that succeeded", grasp_accuracy: "grasp accuracy (p > 0.5)",
    grasp_majority_baseline: "majority-class accuracy", grasp_balanced_accuracy: "grasp balanced accuracy", grasp_auc: "grasp AUC",
    push_mse_std: "push MSE (standardised)", push_rmse: "push RMSE", poke_mse_std: "poke MSE (standardised)",
    poke_rmse: "poke line RMSE", poke_log_slope_rmse: "poke log-slope RMSE", "validation_instance_recall@1": "instance R@1 (validation views)",
    validation_instance_mAP: "instance mAP (validation views)",
  };
  /* What a figure is called on the page. */
  const name = key => NAMES[key] || String(key).replace(/_/g, " ");

  const PUSH = ["x start", "y start", "x final", "y final", "z height"];
  const POKE = ["slope", "intercept"];
  const PERCENT = new Set(["grasp_accuracy", "grasp_balanced_accuracy", "grasp_majority_baseline", "grasp_success_rate"]);

  /* One figure of a model's heads (validation_heads): {text, title}. */
  function head(key, v) {
    if (v === null || v === undefined || (!Array.isArray(v) && !finite(v))) return { text: MISSING, title: why(key) };
    if (key === "push_rmse")
      return { text: v.map((x, i) => `${PUSH[i] || i} ${length(x)}`).join(", "),
               title: "root-mean-square error of the predicted push, per coordinate (robot frame)" };
    if (key === "poke_rmse")
      return { text: v.map((x, i) => `${POKE[i] || i} ${sig(x)}`).join(", "),
               title: "root-mean-square error of the fitted poke line, in the poke readings' own units" };
    if (key.endsWith("_mse_std")) return { text: sig(v), title: "mean squared error on standardised targets: 1 is what predicting the mean scores" };
    if (PERCENT.has(key) || key.includes("recall") || key.includes("mAP")) return { text: pct(v), title: "" };
    if (Array.isArray(v)) return { text: v.map(x => sig(x)).join(", "), title: "" };
    if (Number.isInteger(v)) return { text: String(v), title: "" };
    return { text: sig(v), title: "" };
  }

  return { MISSING, finite, sig, tick, pct, length, why, head, name };
})();

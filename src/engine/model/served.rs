//! A weights document checked against the job whose controller `k̂: X → Û`
//! it claims to be, wherever one is served or verified (`cbc-transfer
//! verify`, the service's controller load). A certificate pins its
//! controller by SHA-256, but a weights document and its certificate can be
//! rewritten together, so the fields a decision rests on are checked
//! against the job itself, never trusted because the sha matches. The
//! format has no separate normalisation (it is folded into the first and
//! last layers): the dimensions and the output clamp are all there is.

use crate::engine::model::job::Job;
use crate::engine::model::problem::Problem;
use crate::engine::nn::mlp::MlpWeights;

/// Where `w` does not fit `job` as its served controller, each problem
/// located by a JSON pointer into the weights document: the input and
/// output dimensions, and an output clamp that must be given and lie inside
/// `Û` (outside it the target was never checked, nor a declared `L_û`
/// sampled). Shape problems of the document itself are
/// [`MlpWeights::problems`]'.
pub fn served_controller_problems(job: &Job, w: &MlpWeights) -> Vec<Problem> {
    let mut problems = Vec::new();
    let mut push = |path: String, message: String| problems.push(Problem { path, message });
    let (n, mh) = (job.n(), job.m_target());
    if w.input_dim != n {
        let message = format!("is {}, the job's state has dimension {n}", w.input_dim);
        push("/input_dim".into(), message);
    }
    if w.output_dim != mh {
        let message = format!(
            "is {}, the job's target input has dimension {mh}",
            w.output_dim
        );
        push("/output_dim".into(), message);
    }
    let u = job.target_input();
    let Some(bounds) = &w.output_bounds else {
        let message = format!(
            "is required: a served controller is clamped inside the target's input set \
             [{:?}, {:?}]",
            u.lo, u.hi
        );
        push("/output_bounds".into(), message);
        return problems;
    };
    if bounds.lower.len() != mh || bounds.upper.len() != mh {
        return problems;
    }
    for i in 0..mh {
        if bounds.lower[i].is_nan() || bounds.lower[i] < u.lo[i] {
            let message = format!(
                "{:?} lies below the target's input set's lower end {:?}: the controller \
                 would answer outside it, where nothing was checked",
                bounds.lower[i], u.lo[i]
            );
            push(format!("/output_bounds/lower/{i}"), message);
        }
        if bounds.upper[i].is_nan() || bounds.upper[i] > u.hi[i] {
            let message = format!(
                "{:?} lies above the target's input set's upper end {:?}: the controller \
                 would answer outside it, where nothing was checked",
                bounds.upper[i], u.hi[i]
            );
            push(format!("/output_bounds/upper/{i}"), message);
        }
    }
    problems
}

use cari::models::ensemble::*;
use cari::nn::dense::DenseGrad;
use cari::rng::Rng;
use std::collections::BTreeMap;

/// Finite-difference check of every parameter group's gradient (a random direction per
/// layer) and of the bound gradients, for ROMI's and CARI's networks and OfflineRL's recipe.
#[test]
#[allow(clippy::needless_range_loop)]
fn gradients_match_finite_differences() {
    let romi = EnsembleConfig {
        members: 1,
        elites: 1,
        hidden: vec![8, 8],
        hidden_decay: vec![1e-2, 2e-2],
        head_decay: 3e-2,
        ..Default::default()
    };
    let cari = EnsembleConfig { context: Context::Linear, context_dim: 6, ..romi.clone() };
    // CDG's CABI model: the log-std NLL shared over 3 members, coupled decay on every parameter.
    let offlinerl = EnsembleConfig { members: 3, recipe: Recipe::Offlinerl, ..romi.clone() };
    for cfg in [romi, cari, offlinerl] {
        let (inp, out, rows) = (5, 4, 9);
        let mut e = Ensemble::new(cfg, inp, out, 3).unwrap();
        e.max_logvar = vec![0.3, -0.2, 0.1, 0.4];
        e.min_logvar = vec![-2.0, -1.5, -3.0, -2.5];
        let mut r = Rng::new(11);
        // Non-zero biases, so a bias term of the decay is checked too (they start at zero).
        for l in e.members[0].layers_mut() {
            l.b.iter_mut().for_each(|b| *b = 0.3 * r.normal() as f32);
        }
        let x: Vec<f32> = (0..rows * inp).map(|_| r.normal() as f32).collect();
        let y: Vec<f32> = (0..rows * out).map(|_| r.normal() as f32).collect();
        let g = e.member_grad(0, &x, &y, rows);
        let loss_of = |e: &Ensemble| e.member_grad(0, &x, &y, rows).loss;
        let n_layers = e.members[0].layers().len();
        let analytic: Vec<(Vec<f32>, Vec<f32>)> = {
            let mut gl: Vec<&DenseGrad> = g.hidden.iter().collect();
            gl.extend(g.context.iter());
            gl.push(&g.mean);
            gl.push(&g.logvar);
            gl.iter().map(|g| (g.w.clone(), g.b.clone())).collect()
        };
        for li in 0..n_layers {
            for part in 0..2 {
                let mut dir = Rng::new(100 + li as u64 * 2 + part);
                let len = if part == 0 { e.members[0].layers()[li].w.len() } else { e.members[0].layers()[li].b.len() };
                let v: Vec<f32> = (0..len).map(|_| dir.normal() as f32).collect();
                let an: f64 = v
                    .iter()
                    .zip(if part == 0 { &analytic[li].0 } else { &analytic[li].1 })
                    .map(|(a, b)| (*a as f64) * (*b as f64))
                    .sum();
                let h = 1e-3f32;
                let mut ep = e.clone();
                let mut em = e.clone();
                {
                    let lp = &mut ep.members[0].layers_mut()[li];
                    let tp = if part == 0 { &mut lp.w } else { &mut lp.b };
                    tp.iter_mut().zip(&v).for_each(|(p, d)| *p += h * d);
                    let lm = &mut em.members[0].layers_mut()[li];
                    let tm = if part == 0 { &mut lm.w } else { &mut lm.b };
                    tm.iter_mut().zip(&v).for_each(|(p, d)| *p -= h * d);
                }
                let num = (loss_of(&ep) - loss_of(&em)) / (2.0 * h as f64);
                let rel = (an - num).abs() / an.abs().max(num.abs()).max(1e-3);
                assert!(rel < 2e-2, "layer {li} part {part}: analytic {an}, numeric {num}");
            }
        }
        // Bounds (the 0.01 penalties are added by the trainer, not member_grad).
        for (which, an) in [(0, &g.dmax), (1, &g.dmin)] {
            for k in 0..out {
                let h = 1e-3f32;
                let mut ep = e.clone();
                let mut em = e.clone();
                if which == 0 {
                    ep.max_logvar[k] += h;
                    em.max_logvar[k] -= h;
                } else {
                    ep.min_logvar[k] += h;
                    em.min_logvar[k] -= h;
                }
                let num = (loss_of(&ep) - loss_of(&em)) / (2.0 * h as f64);
                let a = an[k] as f64;
                assert!((a - num).abs() < 2e-2 * a.abs().max(num.abs()).max(1e-2), "bound {which}[{k}]: {a} vs {num}");
            }
        }
    }
}

#[test]
fn save_load_round_trip() {
    let e = Ensemble::new(EnsembleConfig { members: 3, elites: 2, ..EnsembleConfig::cari() }, 7, 5, 1).unwrap();
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("m.safetensors");
    e.save(&p, &BTreeMap::new()).unwrap();
    let (l, meta) = Ensemble::load(&p).unwrap();
    assert_eq!(l, e);
    assert_eq!(meta["format"], "cari-ensemble");
}

/// The offlinerl recipe's loss is OfflineRL's: the mean Gaussian NLL of log-std `ls` over
/// members, rows and outputs (`-Normal(mu, exp(ls)).log_prob(y).mean()`, CDG
/// `cabi/offlinerl/algo/modelbase/cabi.py:374-376`) plus ½·7.5e-5·‖θ‖² over every weight and
/// bias; its predicted log-variance is twice the soft-clamped log-std, and its bounds start at
/// OfflineRL's [−5, 1].
#[test]
fn offlinerl_loss_is_the_mean_gaussian_nll() {
    let cfg = EnsembleConfig {
        members: 4,
        elites: 2,
        hidden: vec![6],
        hidden_decay: vec![0.0],
        recipe: Recipe::Offlinerl,
        ..Default::default()
    };
    let (inp, out, rows) = (3, 2, 5);
    let mut e = Ensemble::new(cfg, inp, out, 9).unwrap();
    assert_eq!((e.max_logvar.clone(), e.min_logvar.clone()), (vec![1.0; out], vec![-5.0; out]));
    let mut r = Rng::new(4);
    // Biases start at zero; large ones make their share of the decay visible.
    for l in e.members[1].layers_mut() {
        l.b.iter_mut().for_each(|b| *b = 30.0 * r.normal() as f32);
    }
    let x: Vec<f32> = (0..rows * inp).map(|_| r.normal() as f32).collect();
    let y: Vec<f32> = (0..rows * out).map(|_| r.normal() as f32).collect();
    let (mu, lv) = e.predict_member(1, &x);
    let mut nll = 0.0f64;
    for ((m, l), t) in mu.iter().zip(&lv).zip(&y) {
        let ls = (*l as f64) / 2.0;
        // Soft bounds: the outer softplus lifts the top by at most ln(1 + e^(min − max)) = 0.0025.
        assert!((-5.0..=1.0025).contains(&ls), "log-std {ls} outside the bounds");
        let z = (*t as f64 - *m as f64) / ls.exp();
        nll += 0.5 * z * z + ls + 0.5 * (2.0 * std::f64::consts::PI).ln();
    }
    let l2: f64 = e.members[1].layers().iter().flat_map(|l| l.w.iter().chain(&l.b)).map(|w| (*w as f64).powi(2)).sum();
    let want = nll / (4 * rows * out) as f64 + 0.5 * OFFLINERL_WEIGHT_DECAY as f64 * l2;
    let got = e.member_grad(1, &x, &y, rows).loss;
    assert!((got - want).abs() < 1e-5 * want.abs().max(1.0), "loss {got}, OfflineRL's {want}");
    // A MOPO ensemble of the same shape keeps MOPO's log-variance bounds.
    let mopo = Ensemble::new(EnsembleConfig { recipe: Recipe::Mopo, ..e.cfg.clone() }, inp, out, 9).unwrap();
    assert_eq!((mopo.max_logvar[0], mopo.min_logvar[0]), (0.5, -10.0));
}

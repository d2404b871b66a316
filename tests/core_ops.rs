//! Finite-difference gradient checks of every op of the tape, at several shapes, including masks
//! and the attention's relative-position bias (see `tempo::tensor::gradcheck` for the method).

use tempo::tensor::gradcheck::{Input, assert_grads, check};
use tempo::tensor::{GruWeights, ParamStore, RelBias, Tape, Unary, Var, t5_buckets};

const TOL: f64 = 1e-2;

fn randn(shape: &[usize], seed: u64) -> Input {
    Input::randn(shape, 1.0, 0.0, seed)
}

fn run(name: &str, inputs: &[Input], f: &dyn Fn(&mut Tape, &[Var]) -> Var) {
    assert_grads(name, &ParamStore::new(), inputs, f, TOL);
}

#[test]
fn checker_catches_a_wrong_gradient() {
    // y = detach(x) ⊙ x: the tape sees dy/dx = x, finite differences see 2x.
    let f = |t: &mut Tape, v: &[Var]| {
        let c = t.detach(v[0]);
        t.mul(c, v[0])
    };
    let res = check(&ParamStore::new(), &[randn(&[4, 5], 1)], &f, 1e-2, 3, 7);
    assert!(res[0].rel_err > 0.3, "a wrong gradient passed: {res:?}");
}

#[test]
fn linear_and_bmm() {
    for (n, i, o) in [(1, 1, 1), (5, 3, 4), (17, 8, 6)] {
        run(
            "linear",
            &[randn(&[n, i], 1), randn(&[o, i], 2), randn(&[o], 3)],
            &|t, v| t.linear(v[0], v[1], Some(v[2])),
        );
        run(
            "linear no bias",
            &[randn(&[2, n, i], 4), randn(&[o, i], 5)],
            &|t, v| t.linear(v[0], v[1], None),
        );
    }
    for f in [Unary::Relu, Unary::Tanh, Unary::Sigmoid, Unary::Gelu] {
        run(
            "linear+act",
            &[
                away_from_zero(&[7, 3], 8),
                randn(&[5, 3], 9),
                randn(&[5], 10),
            ],
            &move |t, v| t.linear_act(v[0], v[1], Some(v[2]), f),
        );
    }
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        let (b, m, k, n) = (3, 4, 5, 2);
        let a = if ta { [b, k, m] } else { [b, m, k] };
        let bb = if tb { [b, n, k] } else { [b, k, n] };
        run("bmm", &[randn(&a, 6), randn(&bb, 7)], &move |t, v| {
            t.bmm(v[0], v[1], ta, tb)
        });
    }
}

#[test]
fn elementwise_binary_and_affine() {
    for (a, b) in [
        (vec![3, 4], vec![3, 4]),
        (vec![2, 3, 4], vec![4]),
        (vec![2, 3, 4], vec![3, 4]),
    ] {
        run("add", &[randn(&a, 1), randn(&b, 2)], &|t, v| {
            t.add(v[0], v[1])
        });
        run("sub", &[randn(&a, 1), randn(&b, 2)], &|t, v| {
            t.sub(v[0], v[1])
        });
        run("mul", &[randn(&a, 3), randn(&b, 4)], &|t, v| {
            t.mul(v[0], v[1])
        });
    }
    run("affine", &[randn(&[7, 3], 5)], &|t, v| {
        t.affine(v[0], -1.7, 0.3)
    });
    // Aliased inputs: x ⊙ x and x + x.
    run("mul alias", &[randn(&[6], 6)], &|t, v| t.mul(v[0], v[0]));
    run("add alias", &[randn(&[6], 6)], &|t, v| t.add(v[0], v[0]));
}

/// Values of `shape` at least 0.2 away from zero (ReLU's and GELU's kink region).
fn away_from_zero(shape: &[usize], seed: u64) -> Input {
    let mut x = randn(shape, seed);
    x.data
        .iter_mut()
        .for_each(|v| *v = v.signum() * (v.abs() + 0.2));
    x
}

#[test]
fn unary_functions() {
    for f in [
        Unary::Relu,
        Unary::Gelu,
        Unary::Sigmoid,
        Unary::Tanh,
        Unary::Softplus,
        Unary::Exp,
    ] {
        for shape in [vec![5], vec![3, 7]] {
            run(
                &format!("{f:?}"),
                &[away_from_zero(&shape, 9)],
                &move |t, v| t.unary(v[0], f),
            );
        }
    }
    let pos = Input::randn([4, 4], 0.3, 2.0, 3);
    run("sqrt", &[pos], &|t, v| t.unary(v[0], Unary::Sqrt));
}

#[test]
fn layout_ops() {
    for axis in 0..3 {
        let (mut s1, mut s2) = (vec![2, 3, 4], vec![2, 3, 4]);
        s2[axis] = 5;
        s1[axis] = 1;
        run("concat", &[randn(&s1, 1), randn(&s2, 2)], &move |t, v| {
            t.concat(&[v[0], v[1]], axis)
        });
        run("slice", &[randn(&[3, 4, 5], 3)], &move |t, v| {
            t.slice(v[0], axis, 1, 2)
        });
    }
    run("reshape", &[randn(&[2, 3, 4], 4)], &|t, v| {
        let r = t.reshape(v[0], [6, 4]);
        t.mul(r, r)
    });
}

#[test]
fn layer_norm() {
    for shape in [vec![1, 8], vec![5, 8], vec![2, 70, 16]] {
        let d = *shape.last().unwrap();
        let g = Input::randn([d], 0.5, 1.0, 2);
        run(
            "layer_norm",
            &[randn(&shape, 1), g, randn(&[d], 3)],
            &|t, v| t.layer_norm(v[0], v[1], v[2], 1e-5),
        );
    }
}

#[test]
fn attention_with_and_without_bias() {
    // 70 steps: several row blocks of the causal triangle, the last one partial.
    for (b, len, heads, dh) in [(1, 1, 1, 2), (2, 5, 2, 3), (2, 20, 4, 4), (1, 70, 2, 3)] {
        let d = heads * dh;
        let qkv = randn(&[b, len, 3 * d], 1);
        run("attention", std::slice::from_ref(&qkv), &move |t, v| {
            t.attention(v[0], heads, None)
        });
        if len == 1 {
            continue; // one key: the bias cancels in the softmax
        }
        // 6 buckets so that several distances share one (log buckets beyond distance 3).
        let buckets = t5_buckets(len, 6, 16);
        let table = randn(&[heads, 6], 2);
        run("attention+bias", &[qkv, table], &move |t, v| {
            let bias = RelBias {
                table: v[1],
                buckets: buckets.clone(),
            };
            t.attention(v[0], heads, Some(bias))
        });
    }
}

/// The fused `linear_act` is `linear` then `unary`, bit for bit, in its value and in every
/// gradient.
#[test]
fn fused_linear_activation_equals_the_two_ops() {
    let inputs = [randn(&[33, 6], 11), randn(&[9, 6], 12), randn(&[9], 13)];
    for f in [Unary::Relu, Unary::Tanh, Unary::Sigmoid] {
        let both = |fused: bool| {
            let store = ParamStore::new();
            let mut t = Tape::new(&store);
            let v: Vec<Var> = inputs
                .iter()
                .map(|i| t.leaf(&i.data, i.shape, true))
                .collect();
            let y = if fused {
                t.linear_act(v[0], v[1], Some(v[2]), f)
            } else {
                let z = t.linear(v[0], v[1], Some(v[2]));
                t.unary(z, f)
            };
            let y2 = t.mul(y, y);
            let loss = t.sum(y2);
            t.backward_seeded(loss, &[1.0]);
            let mut out = vec![t.value(y).to_vec()];
            out.extend(v.iter().map(|&x| t.grad(x).expect("a gradient").to_vec()));
            out
        };
        assert_eq!(both(true), both(false), "{f:?}");
    }
}

/// A linear layer over a one-hot input wider than 512 takes the products over its non-zeros
/// (`tensor::ops::sparse`): its weight and bias gradients against finite differences (the
/// weight's both fresh and added to a second, fused use of it), its outputs against the same
/// layer on a dense input that differs only by a value of 1e-30 in each entry (the GEMM path),
/// and the fused activation with a bias against the two ops, bit for bit.
#[test]
fn linear_over_one_hot_inputs() {
    let (n, i, o) = (40, 2201, 6);
    let mut x = vec![0.0f32; n * i];
    for r in 0..n {
        for cell in 0..i / 13 {
            if (r * 7 + cell * 3) % 5 != 0 {
                x[r * i + cell * 13 + (r + cell) % 13] = 1.0;
            }
        }
    }
    assert!(
        tempo::tensor::ops::sparse::is_sparse(&x, n, i),
        "the sparse path"
    );
    let sparse_x = x.clone();
    run(
        "linear over one-hot rows",
        // Small weights keep the tanh off its saturation (each row has ≈ 135 ones).
        &[Input::randn([o, i], 0.05, 0.0, 1), randn(&[o], 2)],
        &move |t, v| {
            let x = t.input(&sparse_x, [n, i]);
            let y = t.linear(x, v[0], Some(v[1]));
            let y2 = t.linear_act(x, v[0], None, Unary::Tanh);
            t.add(y, y2)
        },
    );
    let dense_x: Vec<f32> = x
        .iter()
        .map(|v| if *v == 0.0 { 1e-30 } else { *v })
        .collect();
    let w = randn(&[o, i], 3).data;
    let store = ParamStore::new();
    let out = |x: &[f32]| {
        let mut t = Tape::new(&store);
        let x = t.input(x, [n, i]);
        let w = t.input(&w, [o, i]);
        let y = t.linear(x, w, None);
        t.value(y).to_vec()
    };
    for (a, b) in out(&x).iter().zip(out(&dense_x)) {
        assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
    }
    let bias = randn(&[o], 4).data;
    let mut t = Tape::new(&store);
    let (xv, wv, bv) = (
        t.input(&x, [n, i]),
        t.input(&w, [o, i]),
        t.input(&bias, [o]),
    );
    let fused = t.linear_act(xv, wv, Some(bv), Unary::Tanh);
    let z = t.linear(xv, wv, Some(bv));
    let two = t.unary(z, Unary::Tanh);
    let bits = |v: Var| t.value(v).iter().map(|f| f.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(fused), bits(two), "fused tanh over one-hot rows");
}

/// Each op's backward both starting an input's gradient (fresh buffer, overwritten) and adding
/// to one that a later op already gave it: `x` feeds the op and, after it on the tape, a second
/// term `x ⊙ x` whose backward runs first.
#[test]
fn gradients_add_to_earlier_terms() {
    let with_square = |t: &mut Tape, x: Var, y: Var| {
        let sq = t.mul(x, x);
        let sq = t.sum(sq);
        let y = t.sum(y);
        t.add(y, sq)
    };
    let (heads, len) = (2, 40);
    run(
        "attention",
        &[randn(&[2, len, 3 * 2 * heads], 1)],
        &move |t, v| {
            let y = t.attention(v[0], heads, None);
            with_square(t, v[0], y)
        },
    );
    run(
        "linear",
        &[randn(&[9, 5], 2), randn(&[4, 5], 3), randn(&[4], 4)],
        &move |t, v| {
            let y = t.linear(v[0], v[1], Some(v[2]));
            let y = with_square(t, v[0], y);
            let w = with_square(t, v[1], y);
            t.add(w, y)
        },
    );
    run(
        "layer_norm",
        &[randn(&[3, 7, 8], 5), randn(&[8], 6), randn(&[8], 7)],
        &|t, v| {
            let y = t.layer_norm(v[0], v[1], v[2], 1e-5);
            with_square(t, v[0], y)
        },
    );
    run("gelu", &[randn(&[4, 6], 8)], &|t, v| {
        let y = t.gelu(v[0]);
        with_square(t, v[0], y)
    });
    run("add", &[randn(&[4, 6], 9), randn(&[6], 10)], &|t, v| {
        let y = t.add(v[0], v[1]);
        let y = t.mul(y, y);
        let y = with_square(t, v[0], y);
        with_square(t, v[1], y)
    });
}

fn gru_inputs(b: usize, len: usize, i: usize, h: usize) -> Vec<Input> {
    vec![
        randn(&[b, len, i], 1),
        Input::randn([3 * h, i], 0.5, 0.0, 2),
        Input::randn([3 * h, h], 0.5, 0.0, 3),
        Input::randn([3 * h], 0.5, 0.0, 4),
        Input::randn([3 * h], 0.5, 0.0, 5),
        Input::randn([b, h], 0.5, 0.0, 6),
    ]
}

fn gru_weights(v: &[Var]) -> GruWeights {
    GruWeights {
        wih: v[1],
        whh: v[2],
        bih: v[3],
        bhh: v[4],
    }
}

#[test]
fn gru_sequence() {
    for (b, len, i, h) in [(1, 1, 2, 3), (2, 4, 3, 5), (3, 9, 4, 4)] {
        let inp = gru_inputs(b, len, i, h);
        run("gru h0", &inp, &|t, v| {
            t.gru(v[0], Some(v[5]), gru_weights(v))
        });
        if len > 1 {
            // (from a zero state, weight_hh has no effect on the first step)
            run("gru", &inp[..5], &|t, v| t.gru(v[0], None, gru_weights(v)));
        }
    }
}

#[test]
fn linear_scan() {
    for (b, len, d) in [(1, 1, 3), (2, 6, 4), (3, 30, 5)] {
        // Decays in (0, 1) as Hawk's RG-LRU produces them.
        let mut a = randn(&[b, len, d], 1);
        a.data.iter_mut().for_each(|v| *v = 0.5 + 0.4 * v.tanh());
        let inp = [a, randn(&[b, len, d], 2), randn(&[b, d], 3)];
        run("scan h0", &inp, &|t, v| t.scan(v[0], v[1], Some(v[2])));
        if len > 1 {
            // (from a zero state, the first decay has no effect)
            run("scan", &inp[..2], &|t, v| t.scan(v[0], v[1], None));
        }
    }
}

#[test]
fn cross_entropy_with_mask() {
    for (n, c) in [(1, 2), (7, 4), (40, 9)] {
        let targets: Vec<u32> = (0..n).map(|i| ((i * 7 + 3) % c) as u32).collect();
        let mask: Vec<f32> = (0..n)
            .map(|i| {
                if i % 3 == 1 {
                    0.0
                } else {
                    1.0 + (i % 2) as f32
                }
            })
            .collect();
        let (t1, t2) = (targets.clone(), targets.clone());
        run("xent", &[randn(&[n, c], 1)], &move |t, v| {
            t.cross_entropy(v[0], &t1, None)
        });
        if n > 1 {
            run("xent mask", &[randn(&[n, c], 2)], &move |t, v| {
                t.cross_entropy(v[0], &t2, Some(&mask))
            });
        }
    }
}

#[test]
fn log_prob_per_row() {
    for (shape, c) in [(vec![1], 3), (vec![6], 4), (vec![2, 5], 7)] {
        let n: usize = shape.iter().product();
        let targets: Vec<u32> = (0..n).map(|i| ((i * 5 + 1) % c) as u32).collect();
        let mut full = shape.clone();
        full.push(c);
        run("log_prob", &[randn(&full, 3)], &move |t, v| {
            t.log_prob(v[0], &targets)
        });
    }
    // The values: ln softmax of each row at its target.
    let rows = [[1.0f32, 2.0, 0.5], [-1.0, 0.0, 3.0]];
    let mut t = Tape::without_params();
    let x = t.input(rows.as_flattened(), [2, 3]);
    let lp = t.log_prob(x, &[1, 2]);
    for ((row, y), &got) in rows.iter().zip([1, 2]).zip(t.value(lp)) {
        let lse = row.iter().map(|v| v.exp()).sum::<f32>().ln();
        assert!((row[y] - lse - got).abs() < 1e-6, "{row:?}: {got}");
    }
}

#[test]
fn log_softmax_per_row() {
    for shape in [vec![1, 2], vec![6, 4], vec![2, 5, 7]] {
        run("log_softmax", &[randn(&shape, 5)], &|t, v| {
            t.log_softmax(v[0])
        });
    }
    // The values, and a class ruled out by a logit of −10⁹: probability 0.
    let mut t = Tape::without_params();
    let x = t.input(&[1.0, 2.0, 0.5, -1e9], [1, 4]);
    let y = t.log_softmax(x);
    let lse = [1.0f32, 2.0, 0.5].iter().map(|v| v.exp()).sum::<f32>().ln();
    for (&got, want) in t.value(y)[..3]
        .iter()
        .zip([1.0 - lse, 2.0 - lse, 0.5 - lse])
    {
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
    assert_eq!(t.value(y)[3].exp(), 0.0);
}

#[test]
fn masked_rows_get_no_gradient() {
    let mut t = Tape::without_params();
    let x = t.leaf(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [3, 2], true);
    let loss = t.cross_entropy(x, &[0, 1, 0], Some(&[1.0, 0.0, 1.0]));
    t.backward_seeded(loss, &[1.0]);
    let g = t.grad(x).unwrap();
    assert_eq!(&g[2..4], &[0.0, 0.0]);
    assert!(g[0] != 0.0 && g[4] != 0.0);
}

#[test]
fn gaussian_and_kl() {
    for shape in [vec![1, 1], vec![5, 3], vec![2, 4, 6]] {
        let d = *shape.last().unwrap();
        let lv = Input::randn(&shape[..], 0.5, 0.0, 3);
        let inp = [randn(&shape, 1), randn(&shape, 2), lv];
        run("gauss", &inp, &|t, v| t.gaussian_loglik(v[0], v[1], v[2]));
        let shared = [
            randn(&shape, 1),
            randn(&shape, 2),
            Input::randn([d], 0.5, 0.0, 4),
        ];
        run("gauss shared var", &shared, &|t, v| {
            t.gaussian_loglik(v[0], v[1], v[2])
        });
        run("kl", &inp[1..], &|t, v| t.kl_std_normal(v[0], v[1]));
    }
}

#[test]
fn reductions() {
    for shape in [vec![1], vec![4, 5], vec![2, 3, 4]] {
        run("sum", &[randn(&shape, 1)], &|t, v| {
            let s = t.mul(v[0], v[0]);
            t.sum(s)
        });
        run("mean", &[randn(&shape, 2)], &|t, v| {
            let s = t.mul(v[0], v[0]);
            t.mean(s)
        });
    }
}

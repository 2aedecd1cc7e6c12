//! Gradient correctness of Prompt-DT: every parameter learns (candle's fused
//! layer norm and softmax would silently stop gradients), the gradient
//! matches finite differences, gradients reach the prompt tensors, and
//! dropout is off in evaluation; and evaluation's fast path (the prompt
//! encoded once, only the last action computed) gives the full pass's action.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use pd_model::{Adaptor, EncodedPrompt, Mode, PromptDt, PromptDtConfig, Tokens};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tiny_config() -> PromptDtConfig {
    PromptDtConfig {
        hidden: 8,
        n_layer: 2,
        n_head: 2,
        n_inner: 16,
        dropout: 0.0,
        max_ep_len: 20,
        ..PromptDtConfig::new(3, 2)
    }
}

fn values(n: usize, phase: f64) -> Vec<f64> {
    (0..n).map(|i| ((i as f64 + phase) * 0.73).sin()).collect()
}

/// `b` sequences of `t` steps, the first `pad` steps of sequence 0 padded.
fn tokens(b: usize, t: usize, pad: usize, phase: f64, dtype: DType) -> Tokens {
    let dev = Device::Cpu;
    let mut mask = vec![1.0; b * t];
    mask[..pad].iter_mut().for_each(|m| *m = 0.0);
    let f = |v: Vec<f64>, shape: &[usize]| {
        Tensor::from_vec(v, shape, &dev)
            .unwrap()
            .to_dtype(dtype)
            .unwrap()
    };
    Tokens {
        states: f(values(b * t * 3, phase), &[b, t, 3]),
        actions: f(
            values(b * t * 2, phase + 1.0)
                .iter()
                .map(|v| v * 0.9)
                .collect(),
            &[b, t, 2],
        ),
        returns_to_go: f(values(b * t, phase + 2.0), &[b, t, 1]),
        timesteps: Tensor::from_vec(
            (0..(b * t) as u32).map(|i| i % t as u32 + 3).collect(),
            (b, t),
            &dev,
        )
        .unwrap(),
        mask: f(mask, &[b, t]),
    }
}

fn model(config: PromptDtConfig, dtype: DType) -> (VarMap, PromptDt) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu);
    let model = PromptDt::new(config, vb).unwrap();
    (varmap, model)
}

#[test]
fn every_parameter_gets_a_gradient() {
    let (varmap, model) = model(tiny_config(), DType::F32);
    let (history, prompt) = (
        tokens(2, 4, 1, 0.0, DType::F32),
        tokens(2, 2, 0, 5.0, DType::F32),
    );
    let loss = model
        .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
        .unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert!(vars.len() > 30, "{} parameters", vars.len());
    for (name, var) in vars.iter() {
        let grad = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name} gets no gradient"));
        let size = grad
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(size > 0.0, "{name}'s gradient is zero");
    }
}

#[test]
fn the_gradient_matches_finite_differences() {
    let (varmap, model) = model(tiny_config(), DType::F64);
    let (history, prompt) = (
        tokens(2, 3, 1, 0.0, DType::F64),
        tokens(2, 2, 0, 5.0, DType::F64),
    );
    let loss = |m: &PromptDt| {
        m.action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let grads = model
        .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
        .unwrap()
        .backward()
        .unwrap();
    let vars = varmap.data().lock().unwrap();
    let eps = 1e-6;
    let mut checked = 0;
    for (name, var) in vars.iter() {
        let analytic = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let original = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        for i in [0, original.len() / 2, original.len() - 1] {
            let mut nudged = original.clone();
            nudged[i] += eps;
            var.set(&Tensor::from_vec(nudged.clone(), var.shape(), &Device::Cpu).unwrap())
                .unwrap();
            let up = loss(&model);
            nudged[i] -= 2.0 * eps;
            var.set(&Tensor::from_vec(nudged, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
            let down = loss(&model);
            var.set(&Tensor::from_vec(original.clone(), var.shape(), &Device::Cpu).unwrap())
                .unwrap();
            let numeric = (up - down) / (2.0 * eps);
            assert!(
                (numeric - analytic[i]).abs() <= 1e-6 + 1e-4 * numeric.abs(),
                "{name}[{i}]: numeric {numeric}, analytic {}",
                analytic[i]
            );
            checked += 1;
        }
    }
    assert!(checked > 90, "{checked} values checked");
}

/// Training's f32 path runs each GPT-2 block as one fused operation
/// (`fused_block.rs`: causal attention by query blocks, dropout inside);
/// other dtypes run the block's layers in candle's operations. With the
/// same weights and dropout masks, the f32 model's loss and every
/// parameter's gradient are the f64 layers' within f32 rounding: over 3
/// blocks (the last asking for the state tokens alone), 2 heads, a padded
/// sequence and 27 tokens, several query blocks each.
#[test]
fn the_fused_blocks_give_the_layers_loss_and_gradients() {
    let config = PromptDtConfig {
        n_layer: 3,
        dropout: 0.1,
        ..tiny_config()
    };
    let (varmap64, model64) = model(config.clone(), DType::F64);
    let (varmap32, model32) = model(config, DType::F32);
    {
        // The same weights in both, made from the names' order (candle's initialisers are unseeded).
        let (from, to) = (
            varmap64.data().lock().unwrap(),
            varmap32.data().lock().unwrap(),
        );
        let mut names: Vec<&String> = from.keys().collect();
        names.sort();
        for (i, name) in names.into_iter().enumerate() {
            let var = &from[name];
            let weights = Tensor::from_vec(
                values(var.elem_count(), i as f64)
                    .iter()
                    .map(|v| 0.3 * v)
                    .collect::<Vec<f64>>(),
                var.shape(),
                &Device::Cpu,
            )
            .unwrap();
            var.set(&weights).unwrap();
            to[name]
                .set(&weights.to_dtype(DType::F32).unwrap())
                .unwrap();
        }
    }
    let run = |model: &PromptDt, varmap: &VarMap, dtype: DType| {
        let (history, prompt) = (tokens(3, 6, 2, 0.0, dtype), tokens(3, 3, 1, 5.0, dtype));
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let loss = model
            .action_loss(&history, Some(&prompt), None, &mut Mode::Train(&mut rng))
            .unwrap();
        let grads = loss.backward().unwrap();
        let values = |t: &Tensor| {
            t.to_dtype(DType::F64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap()
        };
        let vars = varmap.data().lock().unwrap();
        let per_var: std::collections::BTreeMap<String, Vec<f64>> = vars
            .iter()
            .map(|(name, var)| (name.clone(), values(grads.get(var.as_tensor()).unwrap())))
            .collect();
        (values(&loss)[0], per_var)
    };
    let (loss32, grads32) = run(&model32, &varmap32, DType::F32);
    let (loss64, grads64) = run(&model64, &varmap64, DType::F64);
    assert!(
        (loss32 - loss64).abs() <= 1e-5 * loss64.abs(),
        "loss: fused f32 {loss32}, layers f64 {loss64}"
    );
    assert_eq!(grads32.len(), grads64.len());
    for (name, g64) in &grads64 {
        let g32 = &grads32[name];
        let scale = g64.iter().fold(0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}'s gradient is zero");
        for (i, (a, b)) in g32.iter().zip(g64).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * scale,
                "{name}[{i}]: fused f32 {a}, layers f64 {b} (largest {scale})"
            );
        }
    }
}

#[test]
fn gradients_reach_the_prompt_tensors() {
    let (_varmap, model) = model(tiny_config(), DType::F32);
    let history = tokens(2, 4, 0, 0.0, DType::F32);
    let prompt = tokens(2, 2, 0, 5.0, DType::F32);
    let (states, actions, rtg) = (
        Var::from_tensor(&prompt.states).unwrap(),
        Var::from_tensor(&prompt.actions).unwrap(),
        Var::from_tensor(&prompt.returns_to_go).unwrap(),
    );
    let prompt = Tokens {
        states: states.as_tensor().clone(),
        actions: actions.as_tensor().clone(),
        returns_to_go: rtg.as_tensor().clone(),
        ..prompt
    };
    let grads = model
        .action_loss(&history, Some(&prompt), None, &mut Mode::Eval)
        .unwrap()
        .backward()
        .unwrap();
    for (name, var) in [
        ("states", &states),
        ("actions", &actions),
        ("returns-to-go", &rtg),
    ] {
        let size = grads
            .get(var.as_tensor())
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(size > 0.0, "no gradient reaches the prompt's {name}");
    }
}

#[test]
fn dropout_acts_in_training_only_and_no_prompt_runs_too() {
    let (_varmap, model) = model(
        PromptDtConfig {
            dropout: 0.1,
            ..tiny_config()
        },
        DType::F32,
    );
    let (history, prompt) = (
        tokens(2, 4, 1, 0.0, DType::F32),
        tokens(2, 2, 0, 5.0, DType::F32),
    );
    let run = |mode: &mut Mode| {
        model
            .forward(&history, Some(&prompt), None, mode)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(run(&mut Mode::Eval), run(&mut Mode::Eval));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert_ne!(
        run(&mut Mode::Train(&mut rng)),
        run(&mut Mode::Train(&mut rng))
    );
    assert_ne!(run(&mut Mode::Eval), run(&mut Mode::Train(&mut rng)));
    let mt_orl = model
        .forward(&history, None, None, &mut Mode::Eval)
        .unwrap();
    assert_eq!(mt_orl.dims(), [2, 4, 2]);
    assert!(
        mt_orl
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            <= 1.0,
        "tanh keeps actions in [-1, 1]"
    );
}

/// A token-wise stand-in for the Adaptor baseline's modules, different per layer.
struct Affine;

impl Adaptor for Affine {
    fn adapt(&self, layer: usize, hidden: &Tensor) -> candle_core::Result<Tensor> {
        hidden.affine(1.0 + 0.1 * layer as f64, 0.05)
    }
}

#[test]
fn the_next_action_from_an_encoded_prompt_is_the_full_passs_last_action() {
    let (_varmap, model) = model(
        PromptDtConfig {
            n_layer: 3,
            ..tiny_config()
        },
        DType::F32,
    );
    let (b, t) = (3, 5);
    let history = tokens(b, t, 2, 0.0, DType::F32);
    let prompt = tokens(b, 4, 1, 5.0, DType::F32);
    let flat = |x: Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let close = |fast: Vec<f32>, full: Vec<f32>, what: &str| {
        assert_eq!(fast.len(), b * 2);
        for (i, (f, g)) in fast.iter().zip(&full).enumerate() {
            assert!(
                (f - g).abs() <= 1e-5,
                "{what}, value {i}: fast {f}, full {g}"
            );
        }
    };
    for adaptor in [None, Some(&Affine as &dyn Adaptor)] {
        let full = flat(
            model
                .forward(&history, Some(&prompt), adaptor, &mut Mode::Eval)
                .unwrap()
                .narrow(1, t - 1, 1)
                .unwrap(),
        );
        let encoded = model.encode_prompt(&prompt, adaptor).unwrap();
        close(
            flat(
                model
                    .next_action(&history, Some(&encoded), adaptor)
                    .unwrap(),
            ),
            full.clone(),
            "one batch",
        );
        let rows: Vec<EncodedPrompt> = (0..b)
            .map(|i| {
                let row = |x: &Tensor| x.narrow(0, i, 1).unwrap();
                let one = Tokens {
                    states: row(&prompt.states),
                    actions: row(&prompt.actions),
                    returns_to_go: row(&prompt.returns_to_go),
                    timesteps: row(&prompt.timesteps),
                    mask: row(&prompt.mask),
                };
                model.encode_prompt(&one, adaptor).unwrap()
            })
            .collect();
        let stacked = EncodedPrompt::stack(&rows.iter().collect::<Vec<_>>()).unwrap();
        close(
            flat(
                model
                    .next_action(&history, Some(&stacked), adaptor)
                    .unwrap(),
            ),
            full,
            "prompts encoded one by one",
        );
    }
    let mt_orl = flat(
        model
            .forward(&history, None, None, &mut Mode::Eval)
            .unwrap()
            .narrow(1, t - 1, 1)
            .unwrap(),
    );
    close(
        flat(model.next_action(&history, None, None).unwrap()),
        mt_orl,
        "no prompt",
    );
}

/// Split over threads, every environment's action is the whole batch's bit
/// for bit: at Prompt-DT's real widths, so gemm takes the kernels it takes
/// in use, with and without adaptors and prompt.
#[test]
fn the_next_action_split_over_threads_is_the_whole_batchs_bit_for_bit() {
    let (_varmap, model) = model(PromptDtConfig::new(3, 2), DType::F32);
    let (b, t) = (7, 20);
    let history = tokens(b, t, 4, 0.0, DType::F32);
    let prompt = tokens(b, 5, 1, 5.0, DType::F32);
    for adaptor in [None, Some(&Affine as &dyn Adaptor)] {
        let encoded = model.encode_prompt(&prompt, adaptor).unwrap();
        for prompt in [Some(&encoded), None] {
            let run = |parts| {
                model
                    .next_action_in_parts(&history, prompt, adaptor, parts)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            let whole = run(1);
            assert_eq!(whole.len(), b * 2);
            // 7 parts: one environment each; 8 asks for more parts than there are environments.
            for parts in [2, 3, 7, 8] {
                assert_eq!(
                    run(parts),
                    whole,
                    "{parts} parts, prompt {}, adaptor {}",
                    prompt.is_some(),
                    adaptor.is_some()
                );
            }
        }
    }
}

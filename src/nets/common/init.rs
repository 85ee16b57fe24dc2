//! Seeded initialisation of a network's parameters (candle's CPU generator cannot be seeded).

use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Scale of the He-uniform bound of the output layer (parameters named `out.*`), so that the
/// first outputs stay small.
pub const OUT_LAYER_SCALE: f32 = 0.1;

/// A VarMap of `(name, shape, fan-in)` parameters drawn in that order from `seed`: biases 0,
/// weights He-uniform (±√(6 / fan-in)), those of the output layer `out.*` scaled by
/// [`OUT_LAYER_SCALE`].
pub fn he_uniform_varmap(specs: Vec<(String, Vec<usize>, usize)>, seed: u64) -> Result<VarMap> {
    let vm = VarMap::new();
    let mut rng = StdRng::seed_from_u64(seed);
    {
        let mut data = vm.data().lock().unwrap();
        for (name, shape, fan_in) in specs {
            let n: usize = shape.iter().product();
            let vals: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                let bound = (6.0 / fan_in.max(1) as f64).sqrt() as f32;
                let scale = if name.starts_with("out.") {
                    OUT_LAYER_SCALE
                } else {
                    1.0
                };
                (0..n)
                    .map(|_| rng.random_range(-bound..bound) * scale)
                    .collect()
            };
            let t = Tensor::from_vec(vals, shape.as_slice(), &Device::Cpu)?;
            data.insert(name, Var::from_tensor(&t)?);
        }
    }
    Ok(vm)
}

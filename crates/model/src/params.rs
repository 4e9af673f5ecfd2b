//! The model's parameters: one `Var` per name, kept in name order so optimizer state,
//! checkpoints and gradient reports are deterministic.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};

use crate::config::{Init, ParamSpec};
use crate::error::{ModelError, Result};
use crate::Rng;

/// Named trainable tensors.
#[derive(Debug, Clone)]
pub struct Params {
    vars: BTreeMap<String, Var>,
}

impl Params {
    /// Fresh parameters for these specs, drawn from `seed` (each parameter from its own
    /// stream, so adding a parameter does not change the others).
    pub fn init(specs: &[ParamSpec], seed: u64, device: &Device) -> Result<Params> {
        let mut vars = BTreeMap::new();
        for spec in specs {
            vars.insert(
                spec.name.clone(),
                Var::from_tensor(&fresh(spec, seed, device)?)?,
            );
        }
        Ok(Params { vars })
    }

    /// The parameter of that name.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.vars
            .get(name)
            .map(Var::as_tensor)
            .ok_or_else(|| ModelError::Config(format!("no parameter `{name}`")))
    }

    /// Whether there is a parameter of that name.
    pub fn contains(&self, name: &str) -> bool {
        self.vars.contains_key(name)
    }

    /// Every parameter, in name order.
    pub fn vars(&self) -> Vec<(String, Var)> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }

    /// Names in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.vars.keys().map(String::as_str)
    }

    /// Number of scalars.
    pub fn count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Overwrites one parameter's value (shape must match).
    pub fn set(&self, name: &str, value: &Tensor, source: &str) -> Result<()> {
        let var = self
            .vars
            .get(name)
            .ok_or_else(|| ModelError::UnknownTensor {
                file: source.to_string(),
                name: name.to_string(),
            })?;
        if var.dims() != value.dims() {
            return Err(ModelError::Shape {
                file: source.to_string(),
                name: name.to_string(),
                expected: var.dims().to_vec(),
                found: value.dims().to_vec(),
            });
        }
        var.set(&value.to_dtype(DType::F32)?.to_device(var.device())?)?;
        Ok(())
    }

    /// The values as plain tensors (for saving).
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect()
    }

    /// Writes every parameter to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.tensors(), path)?;
        Ok(())
    }

    /// Replaces every parameter with the tensor of the same name from a safetensors file
    /// written by [`Params::save`]: a missing, extra or misshapen tensor is an error naming it.
    pub fn load_exact(&self, path: &Path) -> Result<()> {
        let file = path.display().to_string();
        let tensors = read_safetensors(path)?;
        for name in tensors.keys() {
            if !self.vars.contains_key(name) {
                return Err(ModelError::UnknownTensor {
                    file,
                    name: name.clone(),
                });
            }
        }
        for name in self.vars.keys() {
            let t = tensors.get(name).ok_or_else(|| ModelError::MissingTensor {
                file: file.clone(),
                name: name.clone(),
            })?;
            self.set(name, t, &file)?;
        }
        Ok(())
    }
}

/// Reads a safetensors file onto the CPU, with the file named in the error.
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| ModelError::Weights {
        path: path.display().to_string(),
        why: e.to_string(),
    })
}

/// A parameter's fresh value.
pub fn fresh(spec: &ParamSpec, seed: u64, device: &Device) -> Result<Tensor> {
    let n: usize = spec.shape.iter().product();
    let shape = spec.shape.as_slice();
    let t = match spec.init {
        Init::Normal(std) => {
            let mut rng = Rng::derive(seed, &spec.name);
            Tensor::from_vec(rng.normal_vec(n, std), shape, device)?
        }
        Init::Zeros => Tensor::zeros(shape, DType::F32, device)?,
        Init::Ones => Tensor::ones(shape, DType::F32, device)?,
        Init::Constant(c) => Tensor::from_vec(vec![c as f32; n], shape, device)?,
    };
    Ok(t)
}

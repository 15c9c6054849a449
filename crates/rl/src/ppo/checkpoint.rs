//! PPO checkpoints: the weights and Adam's moments as safetensors, the rest
//! (config, dimensions, counters, observation statistics) as `agent.json`.
//! The run folder (`rl::run`) makes the write atomic.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::Tensor;

use super::{Ppo, PpoConfig};
use crate::normalize::RunningNorm;
use crate::RlError;

impl Ppo {
    fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut named: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().map(|(k, v)| (format!("param.{k}"), v)).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let order: Vec<String> = self.param_names();
        for (i, name) in order.iter().enumerate() {
            named.push((format!("adam.m.{name}"), self.adam.m[i].shallow_clone()));
            named.push((format!("adam.v.{name}"), self.adam.v[i].shallow_clone()));
        }
        named
    }

    /// Names of the trainable variables in `trainable_variables()` order.
    fn param_names(&self) -> Vec<String> {
        let vars = self.vs.variables();
        let trainable = self.vs.trainable_variables();
        trainable
            .iter()
            .map(|t| {
                vars.iter()
                    .find(|(_, v)| v.data_ptr() == t.data_ptr())
                    .map(|(k, _)| k.clone())
                    .expect("every trainable variable is named")
            })
            .collect()
    }

    /// Writes `weights.safetensors` and `agent.json` into `dir` (which the
    /// caller creates and later renames into place).
    pub fn save(&self, dir: &Path) -> Result<(), RlError> {
        Tensor::write_safetensors(&self.named_tensors(), dir.join("weights.safetensors"))?;
        let meta = AgentMeta {
            config: self.config.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            total_steps: self.total_steps,
            updates: self.updates,
            adam_step: self.adam.step,
            learning_rate: self.adam.lr,
            obs_norm: self.obs_norm.clone(),
        };
        let json = serde_json::to_string_pretty(&meta)?;
        std::fs::write(dir.join("agent.json"), json)?;
        Ok(())
    }

    /// Restores an agent saved by `save`.
    pub fn load(dir: &Path) -> Result<Self, RlError> {
        let bad = |message: String| RlError::Checkpoint { path: dir.to_owned(), message };
        let text =
            std::fs::read_to_string(dir.join("agent.json")).map_err(|e| bad(format!("agent.json: {e}")))?;
        let meta: AgentMeta = serde_json::from_str(&text).map_err(|e| bad(format!("agent.json: {e}")))?;
        let mut agent = Self::new(meta.obs_dim, meta.act_dim, meta.config.clone());
        let tensors = Tensor::read_safetensors(dir.join("weights.safetensors"))
            .map_err(|e| bad(format!("weights.safetensors: {e}")))?;
        let tensors: BTreeMap<String, Tensor> = tensors.into_iter().collect();
        let names = agent.param_names();
        let mut vars = agent.vs.variables();
        tch::no_grad(|| -> Result<(), RlError> {
            for (name, var) in vars.iter_mut() {
                let t = tensors
                    .get(&format!("param.{name}"))
                    .ok_or_else(|| bad(format!("missing weight '{name}'")))?;
                if t.size() != var.size() {
                    return Err(bad(format!(
                        "weight '{name}' has shape {:?}, the agent {:?}",
                        t.size(),
                        var.size()
                    )));
                }
                var.copy_(t);
            }
            for (i, name) in names.iter().enumerate() {
                for (which, store) in [("m", &mut agent.adam.m), ("v", &mut agent.adam.v)] {
                    let t = tensors
                        .get(&format!("adam.{which}.{name}"))
                        .ok_or_else(|| bad(format!("missing Adam state for '{name}'")))?;
                    store[i].copy_(t);
                }
            }
            Ok(())
        })?;
        agent.adam.step = meta.adam_step;
        agent.adam.lr = meta.learning_rate;
        agent.total_steps = meta.total_steps;
        agent.updates = meta.updates;
        agent.obs_norm = meta.obs_norm;
        Ok(agent)
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct AgentMeta {
    config: PpoConfig,
    obs_dim: usize,
    act_dim: usize,
    total_steps: u64,
    updates: usize,
    adam_step: i64,
    learning_rate: f64,
    obs_norm: Option<RunningNorm>,
}

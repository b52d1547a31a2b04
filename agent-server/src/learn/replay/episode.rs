//! Episodes: a finished one as replay stores it, and the builder the acting engine fills
//! step by step.
use super::log::{frames_slice, Steps};
use super::Frames;
use crate::spec::ObsSpec;

/// One finished episode: `len` transitions and `len + 1` observations.
/// Step t holds `o_t`, the action `a_t` chosen at it, the transition input `u_t`
/// (δa_t for the continuous residual variants) and the reward `r_t` that followed.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub obs: Frames,
    pub actions: Vec<f32>,
    pub inputs: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
    /// For a chunk that continues a longer episode, what acting carried into its first
    /// step; `None` at an episode's real start (where `a_{−1} = 0`, `o_{−1} = o_0`).
    pub carried: Option<Carried>,
}

/// What came before a chunk's first step: the last observations (oldest first, as many
/// as the agent looks back: one for the ODL's `o_{−1}`, a frame stack's worth for the
/// plug-in agents), `a_{−1}` and `u_{−1}`.
#[derive(Debug, Clone, PartialEq)]
pub struct Carried {
    pub obs: Frames,
    pub action: Vec<f32>,
    pub input: Vec<f32>,
}

impl Carried {
    /// Observations it holds, of `per` values each.
    pub fn frames(&self, per: usize) -> usize {
        self.obs.len().checked_div(per).unwrap_or(0)
    }
}

impl Episode {
    /// A truncated episode at its real start whose transition inputs are its actions (as
    /// `absolute` stores them): the tests' hand-made data.
    #[cfg(test)]
    pub fn truncated(obs: Frames, actions: Vec<f32>, rewards: Vec<f32>) -> Self {
        Episode { obs, inputs: actions.clone(), actions, rewards, terminated: false, truncated: true, carried: None }
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    pub fn bytes(&self) -> usize {
        let carried = self.carried.as_ref().map_or(0, |c| c.obs.bytes() + 4 * (c.action.len() + c.input.len()));
        self.obs.bytes() + 4 * (self.actions.len() + self.inputs.len() + self.rewards.len()) + carried
    }

    /// Values one step holds of observation, action and input.
    fn widths(&self) -> (usize, usize, usize) {
        let n = self.len().max(1);
        (self.obs.len() / (self.len() + 1), self.actions.len() / n, self.inputs.len() / n)
    }

    /// Steps `from..` (without the final observation), for the replay log.
    pub fn steps_from(&self, from: usize) -> Steps {
        Steps::cut(&self.obs, &self.actions, &self.inputs, &self.rewards, self.widths(), from)
    }

    /// The final observation `o_len`.
    pub fn last_obs(&self) -> Frames {
        let o = self.widths().0;
        frames_slice(&self.obs, self.len() * o, (self.len() + 1) * o)
    }
}

/// An episode in progress, as the acting engine collects it step by step.
#[derive(Debug)]
pub struct EpisodeBuilder {
    obs: Frames,
    actions: Vec<f32>,
    inputs: Vec<f32>,
    rewards: Vec<f32>,
    /// Observations pushed (one per Act).
    steps: usize,
    carried: Option<Carried>,
}

impl EpisodeBuilder {
    pub fn new(obs: &ObsSpec) -> Self {
        EpisodeBuilder {
            obs: Frames::empty_for(obs),
            actions: vec![],
            inputs: vec![],
            rewards: vec![],
            steps: 0,
            carried: None,
        }
    }

    /// The next chunk of this episode, starting where this one is: it carries the last
    /// `frames` observations pushed, and the last action and input.
    pub fn continued(&self, obs: &ObsSpec, frames: usize) -> Self {
        let n = self.steps;
        let per = |len: usize| len.checked_div(n).unwrap_or(0);
        let (o, a, u) = (per(self.obs.len()), per(self.actions.len()), per(self.inputs.len()));
        let carried = (n > 0).then(|| Carried {
            obs: frames_slice(&self.obs, n.saturating_sub(frames) * o, n * o),
            action: self.actions[(n - 1) * a..n * a].to_vec(),
            input: self.inputs[(n - 1) * u..n * u].to_vec(),
        });
        EpisodeBuilder { carried, ..EpisodeBuilder::new(obs) }
    }

    pub fn carried(&self) -> Option<&Carried> {
        self.carried.as_ref()
    }

    /// `o_t` and what was chosen at it.
    pub fn push_step(&mut self, obs: &Frames, action: &[f32], input: &[f32]) {
        self.obs.extend(obs);
        self.actions.extend_from_slice(action);
        self.inputs.extend_from_slice(input);
        self.steps += 1;
    }

    /// Steps `from..` with their rewards (those whose reward came), for the replay log.
    pub fn steps_from(&self, from: usize) -> Steps {
        let per = |len: usize| len.checked_div(self.steps).unwrap_or(0);
        let widths = (per(self.obs.len()), per(self.actions.len()), per(self.inputs.len()));
        Steps::cut(&self.obs, &self.actions, &self.inputs, &self.rewards, widths, from)
    }

    /// The reward that followed the last step.
    pub fn push_reward(&mut self, reward: f32) {
        self.rewards.push(reward);
    }

    /// Complete transitions so far.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Appends the last observation `o_T` and stores nothing more.
    pub fn finish(mut self, final_obs: Frames, terminated: bool, truncated: bool) -> Episode {
        self.obs.extend(&final_obs);
        self.seal(terminated, truncated)
    }

    /// An episode cut short (its client closed the session or vanished), as its complete
    /// transitions, truncated; `None` without one. After an Act the action has no
    /// outcome yet, so it goes; after an Observe the next observation never came, so
    /// the last transition goes.
    pub fn into_partial(mut self) -> Option<Episode> {
        let (steps, r) = (self.steps, self.rewards.len());
        let keep = if steps > r { r } else { r.saturating_sub(1) };
        if keep == 0 {
            return None;
        }
        let per_step = |n: usize| n / steps;
        let (a, u, o) = (per_step(self.actions.len()), per_step(self.inputs.len()), per_step(self.obs.len()));
        self.actions.truncate(keep * a);
        self.inputs.truncate(keep * u);
        self.rewards.truncate(keep);
        self.obs.truncate((keep + 1) * o);
        Some(self.seal(false, true))
    }

    /// The buffers grew by doubling; shrinking them keeps replay at its nominal bytes
    /// per step instead of up to twice that.
    fn seal(mut self, terminated: bool, truncated: bool) -> Episode {
        self.obs.shrink_to_fit();
        for v in [&mut self.actions, &mut self.inputs, &mut self.rewards] {
            v.shrink_to_fit();
        }
        Episode {
            obs: self.obs,
            actions: self.actions,
            inputs: self.inputs,
            rewards: self.rewards,
            terminated,
            truncated,
            carried: self.carried,
        }
    }
}

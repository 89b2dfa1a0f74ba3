//! The managed-node state machine of ROS 2 (`lifecycle_msgs`): primary states unconfigured,
//! inactive, active and finalized, and the transitions between them. Pure: [`super::node`]
//! runs the work of each transition (configure loads the checkpoint, activate starts
//! publishing, deactivate stops it and clears the history, cleanup frees the model) and
//! serves the services.

use msg_bridge::msg::lifecycle_msgs::{State, Transition, TransitionDescription};

/// A primary state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Primary {
    Unconfigured,
    Inactive,
    Active,
    Finalized,
}

impl Primary {
    pub fn msg(self) -> State {
        let (id, label) = match self {
            Self::Unconfigured => (State::PRIMARY_STATE_UNCONFIGURED, "unconfigured"),
            Self::Inactive => (State::PRIMARY_STATE_INACTIVE, "inactive"),
            Self::Active => (State::PRIMARY_STATE_ACTIVE, "active"),
            Self::Finalized => (State::PRIMARY_STATE_FINALIZED, "finalized"),
        };
        State {
            id,
            label: label.into(),
        }
    }

    /// Every state a node can report (`~/get_available_states`), transition states too.
    pub fn all_states() -> Vec<State> {
        let mut v: Vec<State> = [
            Self::Unconfigured,
            Self::Inactive,
            Self::Active,
            Self::Finalized,
        ]
        .iter()
        .map(|p| p.msg())
        .collect();
        for (id, label) in [
            (State::TRANSITION_STATE_CONFIGURING, "configuring"),
            (State::TRANSITION_STATE_CLEANINGUP, "cleaningup"),
            (State::TRANSITION_STATE_SHUTTINGDOWN, "shuttingdown"),
            (State::TRANSITION_STATE_ACTIVATING, "activating"),
            (State::TRANSITION_STATE_DEACTIVATING, "deactivating"),
            (State::TRANSITION_STATE_ERRORPROCESSING, "errorprocessing"),
        ] {
            v.push(State {
                id,
                label: label.into(),
            });
        }
        v
    }
}

/// What a transition does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    Configure,
    Cleanup,
    Activate,
    Deactivate,
    Shutdown,
}

/// The transitions out of `from`: (transition id, label, the step, goal state).
fn out_of(from: Primary) -> Vec<(u8, &'static str, Step, Primary)> {
    use Primary::*;
    match from {
        Unconfigured => vec![
            (
                Transition::TRANSITION_CONFIGURE,
                "configure",
                Step::Configure,
                Inactive,
            ),
            (
                Transition::TRANSITION_UNCONFIGURED_SHUTDOWN,
                "shutdown",
                Step::Shutdown,
                Finalized,
            ),
        ],
        Inactive => vec![
            (
                Transition::TRANSITION_CLEANUP,
                "cleanup",
                Step::Cleanup,
                Unconfigured,
            ),
            (
                Transition::TRANSITION_ACTIVATE,
                "activate",
                Step::Activate,
                Active,
            ),
            (
                Transition::TRANSITION_INACTIVE_SHUTDOWN,
                "shutdown",
                Step::Shutdown,
                Finalized,
            ),
        ],
        Active => vec![
            (
                Transition::TRANSITION_DEACTIVATE,
                "deactivate",
                Step::Deactivate,
                Inactive,
            ),
            (
                Transition::TRANSITION_ACTIVE_SHUTDOWN,
                "shutdown",
                Step::Shutdown,
                Finalized,
            ),
        ],
        Finalized => vec![],
    }
}

/// The transitions available from `from` (`~/get_available_transitions`).
pub fn available(from: Primary) -> Vec<TransitionDescription> {
    out_of(from)
        .into_iter()
        .map(|(id, label, _, goal)| TransitionDescription {
            transition: Transition {
                id,
                label: label.into(),
            },
            start_state: from.msg(),
            goal_state: goal.msg(),
        })
        .collect()
}

/// Every transition (`~/get_transition_graph`).
pub fn graph() -> Vec<TransitionDescription> {
    [Primary::Unconfigured, Primary::Inactive, Primary::Active]
        .into_iter()
        .flat_map(available)
        .collect()
}

/// The transition `req` asks for from `from` (by id, or by label when the id is 0, as
/// `ros2 lifecycle set` may send): (its message, the step, the goal state), or why not.
pub fn resolve(from: Primary, req: &Transition) -> Result<(Transition, Step, Primary), String> {
    let found = out_of(from).into_iter().find(|(id, label, _, _)| {
        if req.id != 0 {
            *id == req.id
        } else {
            *label == req.label
        }
    });
    match found {
        Some((id, label, step, goal)) => Ok((
            Transition {
                id,
                label: label.into(),
            },
            step,
            goal,
        )),
        None => Err(format!(
            "transition {} `{}` is not available in state {}",
            req.id,
            req.label,
            from.msg().label
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(id: u8, label: &str) -> Transition {
        Transition {
            id,
            label: label.into(),
        }
    }

    #[test]
    fn transitions_follow_the_ros2_graph() {
        let (_, step, goal) = resolve(Primary::Unconfigured, &t(1, "")).unwrap();
        assert_eq!((step, goal), (Step::Configure, Primary::Inactive));
        let (m, step, goal) = resolve(Primary::Active, &t(0, "shutdown")).unwrap();
        assert_eq!(m.id, Transition::TRANSITION_ACTIVE_SHUTDOWN);
        assert_eq!((step, goal), (Step::Shutdown, Primary::Finalized));
        assert!(resolve(Primary::Unconfigured, &t(3, "activate")).is_err());
        assert!(resolve(Primary::Finalized, &t(1, "configure")).is_err());
        // the inactive-state shutdown id is refused from active
        assert!(resolve(Primary::Active, &t(6, "")).is_err());
        assert_eq!(graph().len(), 7);
        assert_eq!(available(Primary::Inactive).len(), 3);
        assert_eq!(Primary::all_states().len(), 10);
    }
}

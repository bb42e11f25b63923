//! Errors of the kinematics area: URDF problems (each naming the joint or link and the field)
//! and invalid inputs to the kinematic functions. "No inverse-kinematics solution" is not an
//! error: `inverse` returns an empty list and `inverse_nearest` returns `None`.

use thiserror::Error;

/// Everything that can go wrong building or querying an [`super::ArmModel`].
#[derive(Debug, Clone, PartialEq, Error)]
pub enum KinematicsError {
    /// The text is not a URDF document urdf-rs can read.
    #[error("URDF could not be parsed: {message}")]
    UrdfParse {
        /// The parser's message.
        message: String,
    },
    /// The requested tip link is not in the URDF.
    #[error("tip link `{link}` is not a link of the URDF")]
    UnknownTipLink {
        /// The requested tip link.
        link: String,
    },
    /// A joint names a parent or child link that the URDF does not define.
    #[error("joint `{joint}`: field `{field}` names link `{link}`, which the URDF does not define")]
    UnknownLink {
        /// The joint.
        joint: String,
        /// `parent` or `child`.
        field: String,
        /// The missing link.
        link: String,
    },
    /// A link is the child of more than one joint, or the joints form a loop.
    #[error("link `{link}` is the child of more than one joint or part of a loop")]
    NotATree {
        /// The offending link.
        link: String,
    },
    /// More than one link has no parent joint: the URDF is not one tree (a joint is missing).
    #[error(
        "links {roots:?} have no parent joint; the URDF must form one tree (is a joint missing?)"
    )]
    MultipleRoots {
        /// The parentless links.
        roots: Vec<String>,
    },
    /// A joint on the chain has a type the arm model cannot use.
    #[error(
        "joint `{joint}`: field `type` is `{joint_type}`; only `revolute` and `fixed` joints may lie on the arm chain"
    )]
    UnsupportedJointType {
        /// The joint.
        joint: String,
        /// Its URDF type.
        joint_type: String,
    },
    /// The chain from root to tip does not hold exactly six revolute joints.
    #[error("chain `{root}` -> `{tip}` has {found} revolute joints ({names:?}); the arm needs 6")]
    WrongJointCount {
        /// Root link of the chain.
        root: String,
        /// Tip link of the chain.
        tip: String,
        /// How many revolute joints were found.
        found: usize,
        /// Their names, in chain order.
        names: Vec<String>,
    },
    /// A number in a joint is NaN or infinite.
    #[error("joint `{joint}`: field `{field}` is not finite ({value})")]
    NonFiniteJointField {
        /// The joint.
        joint: String,
        /// The field, e.g. `limit.lower`, `origin.xyz[2]`.
        field: String,
        /// The value read.
        value: f64,
    },
    /// Joint limits with `lower >= upper`.
    #[error(
        "joint `{joint}`: field `limit` has lower {lower_rad} rad not below upper {upper_rad} rad"
    )]
    InvalidLimits {
        /// The joint.
        joint: String,
        /// Lower limit read, rad.
        lower_rad: f64,
        /// Upper limit read, rad.
        upper_rad: f64,
    },
    /// A velocity limit that is not positive.
    #[error(
        "joint `{joint}`: field `limit.velocity` is {velocity_rad_s} rad/s; it must be positive"
    )]
    InvalidVelocity {
        /// The joint.
        joint: String,
        /// Velocity read, rad/s.
        velocity_rad_s: f64,
    },
    /// A joint axis of (near) zero length.
    #[error("joint `{joint}`: field `axis.xyz` {axis:?} has (near) zero length")]
    ZeroAxis {
        /// The joint.
        joint: String,
        /// The axis read.
        axis: [f64; 3],
    },
    /// A geometry element of a link that cannot be used.
    #[error("link `{link}`: {element} geometry field `{field}`: {reason}")]
    InvalidGeometry {
        /// The link.
        link: String,
        /// `collision` or `visual`.
        element: String,
        /// The field, e.g. `box.size`, `origin.rpy[1]`.
        field: String,
        /// What is wrong, with the value.
        reason: String,
    },
    /// A joint vector passed in holds a NaN or an infinity.
    #[error("joint vector `{argument}` element {index} ({joint}) is not finite ({value})")]
    NonFiniteJoints {
        /// The argument, e.g. `q_near`.
        argument: String,
        /// Index in chain order.
        index: usize,
        /// Joint name.
        joint: String,
        /// The value.
        value: f64,
    },
    /// A target pose or point passed in holds a NaN or an infinity.
    #[error("`{argument}` is not finite: {detail}")]
    NonFiniteInput {
        /// The argument, e.g. `target`.
        argument: String,
        /// What is not finite.
        detail: String,
    },
    /// A survey specification that makes no sense.
    #[error("region spec field `{field}`: {reason}")]
    InvalidRegion {
        /// The field.
        field: String,
        /// What is wrong, with the value.
        reason: String,
    },
}

//! ROS nodes, publishers and subscriptions on a Zenoh session, declared as rmw_zenoh declares
//! them: data on the topic key expression, a liveliness token per entity, an attachment on
//! every message.

use crate::msg::Message;
use crate::rmw::{self, Attachment, EntityKind, History, NodeId, Qos, Reliability, TopicInfo};
use anyhow::{Result, bail};
use std::marker::PhantomData;
use std::sync::atomic::{AtomicI64, AtomicUsize, Ordering};
use std::time::Duration;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

/// A Zenoh session as one ROS context: the domain and the counter rmw_zenoh numbers nodes and
/// entities with (one counter per context, shared by nodes and their entities).
pub struct RosContext {
    session: Session,
    domain: u32,
    next_id: AtomicUsize,
}

impl RosContext {
    pub fn new(session: Session, domain: u32) -> Self {
        Self {
            session,
            domain,
            next_id: AtomicUsize::new(0),
        }
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    pub fn domain(&self) -> u32 {
        self.domain
    }

    fn next_id(&self) -> usize {
        self.next_id.fetch_add(1, Ordering::Relaxed)
    }
}

/// Checks a ROS name (node namespace or topic) and makes it absolute: a relative topic is
/// resolved against the namespace, as rcl does. `~` (private) names are not supported.
pub fn resolve_name(namespace: &str, name: &str) -> Result<String> {
    let full = if name.starts_with('/') {
        name.to_string()
    } else if namespace == "/" {
        format!("/{name}")
    } else {
        format!("{namespace}/{name}")
    };
    let ok_char = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '/';
    if full.len() < 2
        || full.ends_with('/')
        || full.contains("//")
        || !full.chars().all(ok_char)
        || full
            .split('/')
            .skip(1)
            .any(|t| t.starts_with(|c: char| c.is_ascii_digit()))
    {
        bail!(
            "'{name}' is not a valid ROS topic name (letters, digits and '_' in '/'-separated tokens that do not start with a digit)"
        );
    }
    Ok(full)
}

fn check_namespace(ns: &str) -> Result<()> {
    if ns == "/" {
        return Ok(());
    }
    resolve_name("/", ns)
        .map(|_| ())
        .map_err(|_| anyhow::anyhow!("namespace '{ns}' is not valid: expected '/' or an absolute name such as /robot"))
}

/// A ROS node: its liveliness token lives as long as this value.
pub struct RosNode<'a> {
    ctx: &'a RosContext,
    id: NodeId,
    key: String,
    _token: LivelinessToken,
}

impl<'a> RosNode<'a> {
    pub fn new(ctx: &'a RosContext, namespace: &str, name: &str) -> Result<Self> {
        check_namespace(namespace)?;
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            bail!("node name '{name}' is not valid: letters, digits and '_' only");
        }
        let nid = ctx.next_id();
        let id = NodeId {
            domain: ctx.domain,
            zid: ctx.session.zid().to_string(),
            nid,
            enclave: "/".into(),
            namespace: namespace.into(),
            name: name.into(),
        };
        let key = rmw::liveliness_key(&id, nid, EntityKind::Node, None);
        let token = declare_token(&ctx.session, &key)?;
        Ok(Self {
            ctx,
            id,
            key,
            _token: token,
        })
    }

    /// The node's liveliness key.
    pub fn liveliness_key(&self) -> &str {
        &self.key
    }

    fn topic<M: Message>(&self, topic: &str, qos: Qos) -> Result<TopicInfo> {
        Ok(TopicInfo {
            name: resolve_name(&self.id.namespace, topic)?,
            dds_type: M::DDS_TYPE_NAME.into(),
            type_hash: M::TYPE_HASH.into(),
            qos,
        })
    }

    fn data_key(&self, t: &TopicInfo) -> String {
        rmw::topic_key_expr(self.ctx.domain, &t.name, &t.dds_type, &t.type_hash)
    }

    pub fn publisher<M: Message>(&self, topic: &str, qos: Qos) -> Result<RosPublisher<M>> {
        let info = self.topic::<M>(topic, qos)?;
        let key = rmw::liveliness_key(&self.id, self.ctx.next_id(), EntityKind::Publisher, Some(&info));
        let data_key = self.data_key(&info);
        // As rmw_zenoh: block only for reliable keep-all publishers; keep-last ones drop rather
        // than let a slow subscriber stall the publisher.
        let congestion = match (qos.reliability, qos.history) {
            (Reliability::Reliable, History::KeepAll) => CongestionControl::Block,
            _ => CongestionControl::Drop,
        };
        let publisher = self
            .ctx
            .session
            .declare_publisher(data_key.clone())
            .congestion_control(congestion)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare a publisher on {data_key}: {e}"))?;
        let token = declare_token(&self.ctx.session, &key)?;
        Ok(RosPublisher {
            publisher,
            gid: rmw::gid(&key),
            sequence: AtomicI64::new(1),
            info,
            data_key,
            liveliness_key: key,
            _token: token,
            _message: PhantomData,
        })
    }

    /// Subscribes to `topic`; `callback` runs on a Zenoh thread for every sample, so it should
    /// only hand the sample over.
    pub fn subscribe<M: Message>(
        &self,
        topic: &str,
        qos: Qos,
        callback: impl Fn(Sample) + Send + Sync + 'static,
    ) -> Result<RosSubscription> {
        let info = self.topic::<M>(topic, qos)?;
        let key = rmw::liveliness_key(&self.id, self.ctx.next_id(), EntityKind::Subscription, Some(&info));
        let data_key = self.data_key(&info);
        let subscriber = self
            .ctx
            .session
            .declare_subscriber(data_key.clone())
            .callback(callback)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to {data_key}: {e}"))?;
        let token = declare_token(&self.ctx.session, &key)?;
        Ok(RosSubscription {
            _subscriber: subscriber,
            info,
            data_key,
            liveliness_key: key,
            _token: token,
        })
    }
}

fn declare_token(session: &Session, key: &str) -> Result<LivelinessToken> {
    session
        .liveliness()
        .declare_token(key.to_string())
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare liveliness token {key}: {e}"))
}

pub struct RosPublisher<M> {
    publisher: Publisher<'static>,
    gid: [u8; rmw::GID_LEN],
    sequence: AtomicI64,
    pub info: TopicInfo,
    pub data_key: String,
    pub liveliness_key: String,
    _token: LivelinessToken,
    _message: PhantomData<fn(&M)>,
}

impl<M: Message> RosPublisher<M> {
    pub fn publish(&self, msg: &M) -> Result<()> {
        self.publish_bytes(msg.encode())
    }

    /// Publishes an already CDR-encoded message (used to send deliberately bad frames in tests).
    pub fn publish_bytes(&self, cdr: Vec<u8>) -> Result<()> {
        let attachment = Attachment {
            sequence_number: self.sequence.fetch_add(1, Ordering::Relaxed),
            source_timestamp: rmw::system_time_ns(),
            source_gid: self.gid,
        };
        self.publisher
            .put(cdr)
            .attachment(attachment.encode().to_vec())
            .wait()
            .map_err(|e| anyhow::anyhow!("publishing on {}: {e}", self.info.name))
    }

    pub fn gid(&self) -> [u8; rmw::GID_LEN] {
        self.gid
    }
}

pub struct RosSubscription {
    _subscriber: Subscriber<()>,
    pub info: TopicInfo,
    pub data_key: String,
    pub liveliness_key: String,
    _token: LivelinessToken,
}

/// A received message and the attachment that came with it (`None` if absent or malformed:
/// rmw_zenoh publishers always send one, other Zenoh publishers may not).
pub fn decode_sample<M: Message>(sample: &Sample) -> Result<(M, Option<Attachment>), crate::cdr::CdrError> {
    let bytes = sample.payload().to_bytes();
    let msg = M::decode(&bytes)?;
    let attachment = sample.attachment().and_then(|a| Attachment::decode(&a.to_bytes()).ok());
    Ok((msg, attachment))
}

/// The keys of the liveliness tokens alive under `pattern` (e.g. `@ros2_lv/0/**`), queried as
/// a ROS graph cache does when it starts.
pub fn liveliness_tokens(session: &Session, pattern: &str, timeout: Duration) -> Result<Vec<String>> {
    let replies = session
        .liveliness()
        .get(pattern)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("liveliness query {pattern}: {e}"))?;
    let mut keys = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            keys.push(sample.key_expr().to_string());
        }
    }
    keys.sort();
    Ok(keys)
}

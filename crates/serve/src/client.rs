//! A small Rust client of the protocol (the load benchmark and the tests use it); it behaves as
//! openpi_client's `WebsocketClientPolicy`: metadata on connect, a text frame is an error.

use crate::msgpack_numpy::{DType, NdArray};
use crate::protocol::{IMAGE_KEY, NOISE_SEED_KEY, PROMPT_KEY, STATE_KEY};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::net::TcpStream;
pub use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

pub struct Client {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
    pub metadata: Value,
}

/// A reply, or the server's error text.
#[derive(Debug)]
pub enum Reply {
    Ok(Value),
    Error(String),
}

impl Client {
    /// `url` like `ws://127.0.0.1:8000`.
    pub async fn connect(url: &str, api_key: Option<&str>) -> anyhow::Result<Self> {
        let mut request = url.into_client_request()?;
        if let Some(key) = api_key {
            request.headers_mut().insert("Authorization", format!("Api-Key {key}").parse()?);
        }
        let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
        let metadata = match ws.next().await {
            Some(Ok(Message::Binary(b))) => rmpv::decode::read_value(&mut &b[..])?,
            other => anyhow::bail!("expected the metadata frame, got {other:?}"),
        };
        Ok(Self { ws, metadata })
    }

    /// Sends raw bytes as one binary frame and waits for the answer.
    pub async fn send_raw(&mut self, bytes: Vec<u8>) -> anyhow::Result<Reply> {
        self.send_message(Message::binary(bytes)).await
    }

    /// Sends one frame of any kind (a text frame is not a request) and waits for the answer.
    pub async fn send_message(&mut self, message: Message) -> anyhow::Result<Reply> {
        self.ws.send(message).await?;
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => return Ok(Reply::Ok(rmpv::decode::read_value(&mut &b[..])?)),
                Some(Ok(Message::Text(t))) => return Ok(Reply::Error(t.to_string())),
                Some(Ok(Message::Close(c))) => anyhow::bail!("server closed the connection: {c:?}"),
                Some(Ok(_)) => continue,
                Some(Err(e)) => return Err(e.into()),
                None => anyhow::bail!("server closed the connection"),
            }
        }
    }

    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }
}

/// An observation in openpi's keys: `rgb` is H×W×3 uint8.
pub fn observation(
    h: usize,
    w: usize,
    rgb: Vec<u8>,
    state: [f32; 4],
    prompt: &str,
    noise_seed: Option<u64>,
) -> Vec<u8> {
    let mut map = vec![
        (Value::from(IMAGE_KEY), NdArray { dtype: DType::U8, shape: vec![h, w, 3], data: rgb }.encode()),
        (Value::from(STATE_KEY), NdArray::from_f32(vec![4], &state).encode()),
        (Value::from(PROMPT_KEY), Value::from(prompt)),
    ];
    if let Some(seed) = noise_seed {
        map.push((Value::from(NOISE_SEED_KEY), Value::from(seed)));
    }
    crate::protocol::to_bytes(&Value::Map(map))
}

/// A value of a reply map by key.
pub fn field<'a>(reply: &'a Value, key: &str) -> Option<&'a Value> {
    reply.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v)
}

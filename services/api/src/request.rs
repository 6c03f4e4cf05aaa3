//! What `POST /api/v1/tasks` takes, read and checked: the body, the
//! scenario, the settings.

use anyhow::Result;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::http::{HeaderMap, StatusCode, header};
use serde::Deserialize;
use serde_json::Value;
use utoipa::ToSchema;
use vservo_model::RobotModel;
use vservo_schemas::check::Check;
use vservo_schemas::messages::{Clock, Controller};
use vservo_schemas::{Calibration, Preset, Scenario, ScenarioError};

use crate::state::*;
use crate::*;

/// What `POST /api/v1/tasks` takes; every field optional.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TaskRequest {
    /// Default `hybrid`.
    #[serde(default = "default_controller")]
    pub(crate) controller: Controller,
    /// `{"preset": "table1"}` (or `occlusion`), or a scenario object whose
    /// missing fields take the table1 values; default table1.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub(crate) scenario: Option<Value>,
    /// Default 1.
    #[serde(default = "default_seed")]
    #[schema(minimum = 0)]
    pub(crate) seed: u64,
    /// Default `lockstep`.
    #[serde(default)]
    pub(crate) clock: Clock,
    /// The controller's gains, limits and search
    /// (`schemas/json/control.schema.json`); absent fields take the defaults.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub(crate) control: Option<Value>,
    /// The fusion filter's noises and iterations
    /// (`schemas/json/filter.schema.json`); absent fields take the defaults.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub(crate) filter: Option<Value>,
    /// What the robot knows of itself (`schemas/json/calibration.schema.json`,
    /// whole: `vservo calibration` writes one); default: the scenario's
    /// robot as it believes itself to be.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub(crate) calibration: Option<Value>,
}

/// One settings object of a request: absent, the defaults; not an object
/// or a wrong field, 400; out of bounds, 422; each naming the field.
pub(crate) fn setting<T: serde::de::DeserializeOwned + Default + Check>(
    section: &str,
    value: Option<&Value>,
) -> Result<T, ApiError> {
    value.map_or(Ok(T::default()), |v| section_of(section, v))
}

/// The task's calibration, and the model it reads as: the request's,
/// checked, or the one `scenario`'s robot believes.
pub(crate) fn calibration_of(
    value: Option<&Value>,
    scenario: &Scenario,
) -> Result<(Calibration, RobotModel), ApiError> {
    let Some(v) = value else {
        let model = RobotModel::believed(scenario);
        return Ok((model.calibration(), model));
    };
    let doc: Calibration = section_of("calibration", v)?;
    let model = RobotModel::from_calibration(&doc).map_err(|e| invalid("calibration", &e))?;
    Ok((doc, model))
}

fn invalid(section: &str, e: &vservo_schemas::check::Invalid) -> ApiError {
    ApiError::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid_settings",
        format!("`{section}.{}` {}", e.field, e.message),
    )
}

fn section_of<T: serde::de::DeserializeOwned + Check>(
    section: &str,
    value: &Value,
) -> Result<T, ApiError> {
    if !value.is_object() {
        return Err(ApiError::bad_request(format!(
            "`{section}` must be a JSON object"
        )));
    }
    let settings: T = serde_path_to_error::deserialize(value).map_err(|e| {
        let at = match e.path().to_string() {
            root if root == "." => section.to_string(),
            path => format!("{section}.{path}"),
        };
        ApiError::bad_request(format!("`{at}`: {}", e.inner()))
    })?;
    settings.check().map_err(|e| invalid(section, &e))?;
    Ok(settings)
}

pub(crate) fn default_controller() -> Controller {
    Controller::Hybrid
}

pub(crate) fn default_seed() -> u64 {
    1
}

/// The scenario of a request: a preset by name, or a scenario object whose
/// missing fields take the table1 values.
pub(crate) fn scenario_of(value: Option<Value>) -> Result<Scenario, ApiError> {
    let value = match value {
        None => return Ok(Preset::Table1.scenario()),
        Some(v) => v,
    };
    let Value::Object(map) = &value else {
        return Err(ApiError::bad_request(
            "`scenario` must be an object: {\"preset\": \"table1\"} or a scenario",
        ));
    };
    if let Some(preset) = map.get("preset") {
        if map.len() > 1 {
            return Err(ApiError::bad_request(
                "`scenario` gives a preset and other fields; give one or the other",
            ));
        }
        let name = preset
            .as_str()
            .ok_or_else(|| ApiError::bad_request("`scenario.preset` must be a string"))?;
        return Preset::from_name(name).map(Preset::scenario).map_err(|_| {
            ApiError::bad_request(format!(
                "unknown preset `{name}` in `scenario.preset`; use table1 or occlusion"
            ))
        });
    }
    Scenario::from_json(&value.to_string()).map_err(|e| {
        let message = match e {
            ScenarioError::Invalid { field, message } => {
                format!("`scenario.{field}`: {message}")
            }
            ScenarioError::Parse { path, message } => format!("`scenario.{path}`: {message}"),
            other => other.to_string(),
        };
        ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_scenario",
            message,
        )
    })
}

pub(crate) fn read_body(
    body: Result<Bytes, BytesRejection>,
    headers: &HeaderMap,
) -> Result<Value, ApiError> {
    let body = body.map_err(|e| {
        let status = e.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                status,
                "payload_too_large",
                format!("the request body is over {BODY_LIMIT} bytes"),
            )
        } else {
            ApiError::bad_request(format!("could not read the request body: {e}"))
        }
    })?;
    // A missing type is refused too: a cross-site fetch with a Blob body sends none.
    if !headers
        .get(header::CONTENT_TYPE)
        .and_then(|ct| ct.to_str().ok())
        .is_some_and(|c| c.trim_start().starts_with("application/json"))
    {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send the task as JSON (Content-Type: application/json)",
        ));
    }
    let text = if body.iter().all(u8::is_ascii_whitespace) {
        &b"{}"[..]
    } else {
        &body[..]
    };
    let value: Value = serde_json::from_slice(text)
        .map_err(|e| ApiError::bad_request(format!("the body is not valid JSON: {e}")))?;
    if !value.is_object() {
        return Err(ApiError::bad_request(
            "the body must be a JSON object: {\"controller\", \"scenario\", \"seed\", \"clock\", \"control\", \"filter\", \"calibration\"}",
        ));
    }
    Ok(value)
}

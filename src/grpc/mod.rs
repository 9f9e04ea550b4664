//! The gRPC front end (tonic): `eapshape.v1.ShapeService`, with the
//! standard health service and server reflection beside it (so `grpcurl`
//! works without the proto file).
//!
//! Like the HTTP handlers, these methods only translate messages to and
//! from the [`Service`]; errors map through [`ServiceError::grpc_code`].

use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::proto::shape_service_server::{ShapeService, ShapeServiceServer};
use crate::proto::{self, Frame};
use crate::service::spec::{
    ActuatorSpec, CalibrationSpec, CalibrationTrack, JobSpec, ScheduleSpec,
};
use crate::service::{
    Actuator, FrameRange, JobInfo, Service, ServiceError, ShapeFrame, StoredModel,
};
use crate::solver::{AngleOptOptions, BaselineOptions, TrackOptions};
use crate::tenant::Tenant;
use crate::track::TipTrackJson;

/// The tonic service over the shared service layer.
#[derive(Clone)]
pub struct GrpcApi {
    service: Arc<Service>,
}

impl GrpcApi {
    /// Wraps the service for tonic.
    pub fn server(service: Arc<Service>) -> ShapeServiceServer<GrpcApi> {
        ShapeServiceServer::new(GrpcApi { service }).max_decoding_message_size(256 << 20)
    }

    /// The tenant a call acts for, from its `authorization: Bearer KEY`
    /// metadata (see [`Service::authenticate`]); health and reflection,
    /// separate services, stay open.
    async fn caller<T>(&self, r: &Request<T>) -> Result<Tenant, Status> {
        let value = r.metadata().get("authorization").map(|v| v.as_bytes());
        Ok(self.service.authenticate_bearer(value).await?)
    }
}

type Streamed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

fn track(t: Option<proto::TipTrack>) -> Option<TipTrackJson> {
    t.map(|t| TipTrackJson {
        t: t.t,
        x: t.x,
        y: t.y,
    })
}

/// The further options of a request, in the HTTP API's JSON form.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct OptionsJson {
    #[serde(default, deserialize_with = "crate::json::optional_object")]
    angleopt: Option<AngleOptOptions>,
    #[serde(default, deserialize_with = "crate::json::optional_object")]
    baseline: Option<BaselineOptions>,
    #[serde(default, deserialize_with = "crate::json::optional_object")]
    track_options: Option<TrackOptions>,
}

fn options_json(text: &str) -> Result<OptionsJson, Status> {
    if text.trim().is_empty() {
        return Ok(OptionsJson::default());
    }
    crate::service::spec::parse_json(text.as_bytes(), Some("options_json"))
        .map_err(|e| Status::from(ServiceError::Invalid(e)))
}

fn non_empty(s: String) -> Option<String> {
    (!s.is_empty()).then_some(s)
}

fn job_spec(spec: Option<proto::JobSpec>) -> Result<JobSpec, Status> {
    let spec = spec.ok_or_else(|| Status::invalid_argument("spec: missing"))?;
    let options = options_json(&spec.options_json)?;
    let (track, schedule) = match spec.input {
        Some(proto::job_spec::Input::Track(t)) => (track(Some(t)), None),
        Some(proto::job_spec::Input::Schedule(s)) => (
            None,
            Some(ScheduleSpec {
                voltage: None,
                steps: Some(
                    s.steps
                        .into_iter()
                        .map(|st| crate::model::VoltageStep {
                            t_s: st.t_s,
                            voltage: st.voltage,
                        })
                        .collect(),
                ),
                times: (!s.times.is_empty()).then_some(s.times),
                duration_s: s.duration_s,
                rate_hz: s.rate_hz,
                allow_extrapolation: s.allow_extrapolation,
            }),
        ),
        None => (None, None),
    };
    Ok(JobSpec {
        track,
        schedule,
        actuator_id: non_empty(spec.actuator_id),
        links: spec.links.map(|n| n as usize),
        length_mm: spec.length_mm,
        link_lengths_mm: (!spec.link_lengths_mm.is_empty()).then_some(spec.link_lengths_mm),
        method: non_empty(spec.method),
        angleopt: options.angleopt,
        baseline: options.baseline,
        track_options: options.track_options,
    })
}

fn job(j: JobInfo) -> proto::Job {
    proto::Job {
        id: j.id,
        status: j.status.name().to_string(),
        progress: Some(proto::Progress {
            done: j.progress.done,
            total: j.progress.total,
        }),
        error: j.error.unwrap_or_default(),
        kind: j.kind,
        actuator_id: j.actuator_id.unwrap_or_default(),
        created_at_ms: j.created_at_ms,
        updated_at_ms: j.updated_at_ms,
    }
}

fn actuator(a: Actuator) -> proto::Actuator {
    proto::Actuator {
        id: a.id,
        name: a.name,
        length_mm: a.length_mm,
        width_mm: a.width_mm,
        thickness_mm: a.thickness_mm,
        links: a.links,
        method: a.options.method.name().to_string(),
        options_json: serde_json::to_string(&serde_json::json!({
            "angleopt": a.options.angleopt,
            "baseline": a.options.baseline,
            "track_options": a.options.track,
        }))
        .expect("options serialise"),
        created_at_ms: a.created_at_ms,
    }
}

fn model(m: StoredModel) -> proto::VoltageModel {
    proto::VoltageModel::from_model(&m.model, &m.actuator_id, m.version)
}

#[tonic::async_trait]
impl ShapeService for GrpcApi {
    async fn create_actuator(
        &self,
        r: Request<proto::CreateActuatorRequest>,
    ) -> Result<Response<proto::Actuator>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let options = options_json(&r.options_json)?;
        let spec = ActuatorSpec {
            name: r.name,
            length_mm: r.length_mm,
            width_mm: r.width_mm,
            thickness_mm: r.thickness_mm,
            links: r.links.map(|n| n as usize),
            method: non_empty(r.method),
            angleopt: options.angleopt,
            baseline: options.baseline,
            track_options: options.track_options,
        };
        Ok(Response::new(actuator(
            self.service.create_actuator(&tenant, spec).await?,
        )))
    }

    async fn get_actuator(
        &self,
        r: Request<proto::GetActuatorRequest>,
    ) -> Result<Response<proto::Actuator>, Status> {
        let tenant = self.caller(&r).await?;
        Ok(Response::new(actuator(
            self.service.actuator(&tenant, &r.into_inner().id).await?,
        )))
    }

    async fn list_actuators(
        &self,
        r: Request<proto::ListActuatorsRequest>,
    ) -> Result<Response<proto::ListActuatorsResponse>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let page = self
            .service
            .actuators(
                &tenant,
                non_empty(r.after).as_deref(),
                (r.limit > 0).then_some(r.limit),
            )
            .await?;
        Ok(Response::new(proto::ListActuatorsResponse {
            actuators: page.items.into_iter().map(actuator).collect(),
            next: page.next.unwrap_or_default(),
        }))
    }

    async fn submit_job(
        &self,
        r: Request<proto::SubmitJobRequest>,
    ) -> Result<Response<proto::Job>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let spec = job_spec(r.spec)?;
        Ok(Response::new(job(self
            .service
            .submit(&tenant, spec, non_empty(r.idempotency_key))
            .await?)))
    }

    async fn get_job(
        &self,
        r: Request<proto::GetJobRequest>,
    ) -> Result<Response<proto::Job>, Status> {
        let tenant = self.caller(&r).await?;
        Ok(Response::new(job(self
            .service
            .job(&tenant, &r.into_inner().id)
            .await?)))
    }

    async fn cancel_job(
        &self,
        r: Request<proto::CancelJobRequest>,
    ) -> Result<Response<proto::Job>, Status> {
        let tenant = self.caller(&r).await?;
        Ok(Response::new(job(self
            .service
            .cancel(&tenant, &r.into_inner().id)
            .await?)))
    }

    async fn list_jobs(
        &self,
        r: Request<proto::ListJobsRequest>,
    ) -> Result<Response<proto::ListJobsResponse>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let page = self
            .service
            .jobs(
                &tenant,
                non_empty(r.status).as_deref(),
                non_empty(r.after).as_deref(),
                (r.limit > 0).then_some(r.limit),
            )
            .await?;
        Ok(Response::new(proto::ListJobsResponse {
            jobs: page.items.into_iter().map(job).collect(),
            next: page.next.unwrap_or_default(),
        }))
    }

    async fn get_result(
        &self,
        r: Request<proto::GetResultRequest>,
    ) -> Result<Response<proto::ShapeReport>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let range = FrameRange::new(r.from_frame, r.to_frame, ["from_frame", "to_frame"])
            .map_err(ServiceError::from)?;
        let open = self.service.open_result(&tenant, &r.id, range).await?;
        let report = open.report().await?;
        Ok(Response::new(proto::ShapeReport::of_range(
            &report,
            open.range().start,
        )))
    }

    type WatchJobStream = Streamed<proto::Job>;

    async fn watch_job(
        &self,
        r: Request<proto::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let tenant = self.caller(&r).await?;
        let id = r.into_inner().id;
        let first = self.service.job(&tenant, &id).await?;
        let service = self.service.clone();
        let tenant = tenant.clone();
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(async move {
            let mut last = first;
            if tx.send(Ok(job(last.clone()))).await.is_err() {
                return;
            }
            while !last.status.is_final() {
                match service.next_change(&tenant, &id, Some(&last)).await {
                    Ok(now) => {
                        last = now;
                        if tx.send(Ok(job(last.clone()))).await.is_err() {
                            return;
                        }
                    }
                    Err(e) => {
                        let _ = tx.send(Err(Status::from(e))).await;
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type StreamShapesStream = Streamed<Frame>;

    async fn stream_shapes(
        &self,
        r: Request<proto::StreamShapesRequest>,
    ) -> Result<Response<Self::StreamShapesStream>, Status> {
        let tenant = self.caller(&r).await?;
        let frames = self.service.shapes(&tenant, &r.into_inner().id).await?;
        Ok(Response::new(Box::pin(frames.map(|item| {
            item.map(|frame| match frame {
                ShapeFrame::Live { index, shape } => Frame::from_shape(index, &shape),
                ShapeFrame::Stored { index, frame } => Frame::from_report(index, &frame),
            })
            .map_err(Status::from)
        }))))
    }

    async fn solve(
        &self,
        r: Request<proto::SolveRequest>,
    ) -> Result<Response<proto::ShapeReport>, Status> {
        let tenant = self.caller(&r).await?;
        let spec = job_spec(r.into_inner().spec)?;
        let message = self
            .service
            .solve(&tenant, spec, |report| proto::ShapeReport::from(&report))
            .await?;
        Ok(Response::new(message))
    }

    async fn calibrate(
        &self,
        r: Request<proto::CalibrateRequest>,
    ) -> Result<Response<proto::VoltageModel>, Status> {
        let tenant = self.caller(&r).await?;
        let r = r.into_inner();
        let calibrations = r
            .calibrations
            .into_iter()
            .enumerate()
            .map(|(i, c)| {
                Ok(CalibrationTrack {
                    voltage: c.voltage,
                    track: track(c.track).ok_or_else(|| {
                        Status::invalid_argument(format!("calibrations[{i}].track: missing"))
                    })?,
                })
            })
            .collect::<Result<Vec<_>, Status>>()?;
        let spec = CalibrationSpec {
            calibrations,
            start_at_neutral: r.start_at_neutral,
        };
        Ok(Response::new(model(
            self.service
                .calibrate(&tenant, &r.actuator_id, spec)
                .await?,
        )))
    }

    async fn get_model(
        &self,
        r: Request<proto::GetModelRequest>,
    ) -> Result<Response<proto::VoltageModel>, Status> {
        let tenant = self.caller(&r).await?;
        Ok(Response::new(model(
            self.service
                .model(&tenant, &r.into_inner().actuator_id)
                .await?,
        )))
    }
}

# Event-window sampling, the same for the base policy and every student (docs/embedded_env.md).
event_window: 20                  # steps after an event drawn 1 + event_boost times as often
event_boost: 4.0
